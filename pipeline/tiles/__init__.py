"""The client side of tiles: Web-Mercator tile math, HTTP, and the pooled, retrying tile client."""
