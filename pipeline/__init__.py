"""hexcut's pipeline: scene files, the stage commands and their artifacts."""

__version__ = "0.1.0"
