"""Research tools that measure what limits a task: DAgger collection, the
privileged ceiling, the encoder's localisation and the memory probe."""
