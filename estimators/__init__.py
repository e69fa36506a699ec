"""estimators: placeholder package; filled by later issues (see ARCHITECTURE.md)."""
