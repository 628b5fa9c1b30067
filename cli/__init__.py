"""The gsffkit command line (installed as ``gsffkit.cli``). Thin: one command per stage."""
