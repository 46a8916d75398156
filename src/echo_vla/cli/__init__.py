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
)

# Each module defines `register(app: typer.Typer) -> None`.
_VERB_MODULES = ("hae", "memory", "envs", "policy", "serve", "viz", "eval", "lerobot")


def _register_all() -> None:
    for name in _VERB_MODULES:
        qualified = f"{__name__}.{name}"
        try:
            module = importlib.import_module(qualified)
        except ModuleNotFoundError as exc:  # an area that has not landed yet
            if exc.name == qualified:
                continue
            raise
        module.register(app)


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
