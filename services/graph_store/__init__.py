"""InTAP service: graph_store."""
