"""Python config files, each with a `get_config()`."""
