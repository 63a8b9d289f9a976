"""The hospital file server: media ingest, storage, records and live relay."""
