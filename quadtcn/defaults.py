"""Defaults shared by the CLI, the experiments and the library, in one place (no imports: the CLI
reads them before anything heavy loads)."""

# The paper's window: 0.64 s of past and 0.90 s of future (P = 64, F = 90 at 100 Hz).
PAST = "0.64s"
FUTURE = "0.90s"
