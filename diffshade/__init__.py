"""diffshade."""
