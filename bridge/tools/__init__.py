"""Small command-line tools: ``caws twist``, ``caws estop``, ``caws status``."""
