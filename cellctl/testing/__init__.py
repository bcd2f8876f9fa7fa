"""Test doubles and helpers for cellctl (the ``double`` backend)."""
