"""The command-line entry points, installed as `panojax-train`, `panojax-evaluate`,
`panojax-predict`, `panojax-render`, `panojax-export` and `panojax-check-data` (and run by the
checkout's `bin/*.py` wrappers). Each module's `main(argv=None) -> int` is the exit status.

Each `main` applies `panojax.cpu_setup` (XLA:CPU's process settings) before jax starts: a
process that only imports panojax is left as it is.
"""
