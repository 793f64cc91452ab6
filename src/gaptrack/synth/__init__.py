"""Synthetic studio: scenes, rendering and trials with exact ground truth."""
