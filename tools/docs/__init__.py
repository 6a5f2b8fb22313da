"""Tools that generate documentation from the code (the layer picture of docs/ARCHITECTURE.md)."""
