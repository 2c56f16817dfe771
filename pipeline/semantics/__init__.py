"""Colours to classes: the 15 semantic classes, carto's palettes, and the colour lookup table."""
