"""Label volumes in: readers, geometry, (later) clean-up and provenance."""
