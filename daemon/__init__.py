"""visemespace daemon: the viseme-space core (layouts, stabilisation, PCA, FAPs), the live service and the CLI."""
