"""The core every room stands on: errors, the episode model, the output rule, the executor,
YAML loading, shipped files, offline mode, malloc tuning, images and the recording profile."""
