"""The `epg` command line."""
