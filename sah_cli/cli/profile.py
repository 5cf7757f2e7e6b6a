"""``sah profile``: not built yet (issue 13)."""

PENDING = "the experiments issue (13)"


def run(args, compose) -> int:  # pragma: no cover - replaced when the driver is built
    raise NotImplementedError
