"""StressDream robust policy improvement pipeline."""

__version__ = "0.1.0"
