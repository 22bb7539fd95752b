"""One or a few services over real Zenoh on loopback, in threads or as their own processes."""
