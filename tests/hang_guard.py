"""How long a test's subprocess may go without finishing before it is taken for hung (seconds).

A guard against a hang that would stall CI, not a speed limit: a loaded machine only takes longer."""

HANG_GUARD_S = 1800
