"""ActiveNav agent client (see README.md)."""
