"""`python -m latent_ecl_cli COMMAND ...`: the same as `latent-ecl COMMAND ...`."""

from latent_ecl_cli.main import main

main()
