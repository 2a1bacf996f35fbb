"""The one error of the configuration: every section, the loader and the validator raise it."""


class ConfigError(ValueError):
    """A configuration value or key is wrong; the message names the dotted key."""
