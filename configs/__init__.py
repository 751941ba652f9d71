"""YAML configurations shipped with the package (default.yaml holds the paper\x27s settings)."""
