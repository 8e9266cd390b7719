"""Command-line interface. Each module here defines ``register(subparsers)`` for one command group."""
