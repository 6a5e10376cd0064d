"""The `latent-ecl` command line: one entry point, one subcommand per job.

    latent-ecl train | evaluate | export | compare | sweep | bench | gallery | demo | cmi-pools | envs

Each subcommand is a module here with `main(argv=None, prog=...)`; `scripts/*.py` run the same
code as `python scripts/NAME.py`. The commands parse arguments, call `latent_ecl.api` (or the piece
of the library that does the job) and turn `UserError`s / `EnvError`s into one `error:` line.
This package sits above both `envs/` and `latent_ecl/`: it is the one place that joins them.
"""
