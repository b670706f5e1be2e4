"""Commands that live with their own modules (train, compare) are attached here."""


def register(cli) -> None:
    from models.cmgnet.cli import train

    if "train" not in cli.commands:
        cli.add_command(train)
