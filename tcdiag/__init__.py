"""tcdiag: CAN captures of post-transmission hybrid school buses turned into converter diagnoses."""

__version__ = "0.1.0"
