"""Synthetic datasets with scripted (not human) ratings, for demo weights and end-to-end tests."""
