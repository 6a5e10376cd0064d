#!/usr/bin/env python
"""`latent-ecl evaluate` as a script (the code: latent_ecl_cli/evaluate.py); `--help` lists the options."""

from latent_ecl_cli.main import run_script

if __name__ == "__main__":
    run_script(__file__)
