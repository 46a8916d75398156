"""The `echo-vla` command line. Each area registers its verbs from its own module in this package."""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="echo-vla",
    help="ECHO: hyperbolic hierarchical long-term memory for VLA policies.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # plain click help: rich's option table shows a "<bool>" type on every flag (typer 0.29) and squeezes
    # the help column to ~20 characters at 80 columns, cutting defaults off with an ellipsis
    rich_markup_mode=None,
)

# Each module defines `register(app: typer.Typer) -> None`.
_VERB_MODULES = ("hae", "memory", "envs", "policy", "serve", "viz", "eval", "lerobot")


def _register_all() -> None:
    for name in _VERB_MODULES:
        importlib.import_module(f"{__name__}.{name}").register(app)


@app.command()
def version() -> None:
    """Print the installed echo-vla version."""
    from echo_vla import __version__

    typer.echo(__version__)


_register_all()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
