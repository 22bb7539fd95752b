"""InTAP service: executor."""
