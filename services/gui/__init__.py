"""InTAP service: gui."""
