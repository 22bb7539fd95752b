"""The system as a user meets it: the CLI as processes, the page in Chromium, the demo, the README, whole cells."""
