"""InTAP service: sensor_sim."""
