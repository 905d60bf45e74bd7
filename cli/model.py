"""`mmcd-model`: fit (teacher or KD student), eval, reproduce, stress. Thin: arguments → frozen
config → the module's `run(cfg)`. Each command imports its library module when it runs, so
`--help` does not wait for torch to load (docs/architecture.md §2)."""

import typer

from cli import model_commands

app = typer.Typer(no_args_is_help=True, add_completion=False, help=__doc__)
app.command("fit")(model_commands.fit)
app.command("eval")(model_commands.evaluate)
app.command("reproduce")(model_commands.reproduce)
app.command("stress")(model_commands.stress)

if __name__ == "__main__":
    app()
