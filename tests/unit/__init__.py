"""Pure cores: no Zenoh session, no subprocess (real MuJoCo, SQLite and files are fine)."""
