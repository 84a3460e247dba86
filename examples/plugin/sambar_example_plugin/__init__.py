"""Example plug-ins for sambar-artifacts (see docs/extending.md)."""
