"""InTAP service: segmenter."""
