"""InTAP's common package: skill vocabulary, key names, message schemas, recordings, Zenoh helpers, CLI."""
