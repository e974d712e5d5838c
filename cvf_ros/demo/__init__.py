"""Runnable demos of the whole loop."""
