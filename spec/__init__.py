"""The bundle format specification, shipped as package data (SPEC.md, JSON Schema, examples)."""
