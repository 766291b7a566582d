"""The one exception type a user sees as a single line (the CLI turns it into exit code 2)."""


class CapsprepError(Exception):
    """A user-facing problem: bad input, missing upstream stage, wrong version. Never a bug."""


def run_cli(group, prog: str) -> None:
    """Run a click group so that user mistakes become one line on stderr and a non-zero exit."""
    import sys

    import click

    try:
        rc = group.main(standalone_mode=False, prog_name=prog)
        sys.exit(rc if isinstance(rc, int) else 0)
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)
    except click.ClickException as e:
        click.echo(f"{prog}: error: {e.format_message()}", err=True)
        sys.exit(e.exit_code)
    except (click.exceptions.Abort, KeyboardInterrupt):
        click.echo(f"{prog}: interrupted", err=True)
        sys.exit(130)
    except CapsprepError as e:
        click.echo(f"{prog}: error: {e}", err=True)
        sys.exit(2)
