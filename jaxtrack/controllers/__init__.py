"""Controllers: one file per family, each a pure ``init``/``step`` pair over small pytrees."""
