"""Built-in profiles (YAML), installed as ``labctl.profiles``."""
