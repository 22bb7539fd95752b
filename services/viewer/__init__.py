"""InTAP service: viewer."""
