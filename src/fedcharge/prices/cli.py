"""``fedcharge prices ...`` commands."""

import typer

app = typer.Typer(help="CAISO prices: fetch, fit the offline price model.", no_args_is_help=True)
