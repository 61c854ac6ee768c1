"""Command-line interface (thin): builds configs and calls the library. Imports inside commands."""

from __future__ import annotations

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="packbench")
def main() -> None:
    """packbench: packing datasets and benchmarks for online 3D packing."""


if __name__ == "__main__":
    main()
