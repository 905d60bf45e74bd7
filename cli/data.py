"""`mmcd-data`: generate, show, ingest, split, verify, info. Thin: each command parses its
arguments into its module's frozen config and calls that module's `run(cfg)`."""

import typer

from cli import data_curate, data_generate

app = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__)
app.command("generate")(data_generate.generate)
app.command("show")(data_generate.show)
app.command("ingest")(data_curate.ingest)
app.command("split")(data_curate.split)
app.command("verify")(data_curate.verify)
app.command("info")(data_curate.info)

if __name__ == "__main__":
    app()
