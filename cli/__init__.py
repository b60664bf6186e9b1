"""The `bake` command-line application (click)."""
