"""ActiveNav prediction server (see README.md)."""
