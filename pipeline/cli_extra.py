"""Commands that live with their own modules (train, compare) are attached here."""


def register(cli) -> None:
    return None
