"""Importable helpers for tests (plug-ins named as module:Class)."""
