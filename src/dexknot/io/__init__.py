"""Recording and dataset formats: reading, validation, atomic writing."""
