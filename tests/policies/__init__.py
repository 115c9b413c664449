"""Policy tests. A package so that its conftest.py is `policies.conftest`, not a second
top-level `conftest` shadowing tests/conftest.py (which test modules import from)."""
