"""File formats only: recordings (folder and RealSense .bag), the ingested store and the
``ingest`` stage that fills it, track stores, demonstration episodes and the demo store;
atomic writing for every stage output."""
