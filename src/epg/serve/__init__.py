"""`epg serve`: the HTTP JSON API and the web app over warm maps (above demo, below cli)."""
