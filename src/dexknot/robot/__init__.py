"""The dual-arm dexterous robot: joint order and limits shared by the sim, demos, policy and runtime."""
