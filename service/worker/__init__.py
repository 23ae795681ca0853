"""The cell's worker process: it owns the devices and runs the jobs; the API is its client."""
