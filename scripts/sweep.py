#!/usr/bin/env python
"""`latent-ecl sweep` as a script (the code: latent_ecl_cli/sweep.py); `--help` lists the options."""

from latent_ecl_cli.main import run_script

if __name__ == "__main__":
    run_script(__file__)
