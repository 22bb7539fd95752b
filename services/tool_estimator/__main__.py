"""`python -m services.tool_estimator [flags]`: run the tool estimator service (as `intap tool-estimator`)."""

from __future__ import annotations

import argparse
import logging
import sys

from services.tool_estimator.service import ToolEstimatorService
from shared.session import add_zenoh_args


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.tool_estimator",
                                     description=ToolEstimatorService.__doc__)
    add_zenoh_args(parser)
    ToolEstimatorService.add_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        svc = ToolEstimatorService.from_args(args)
    except ValueError as e:
        print(f"intap tool-estimator: {e}", file=sys.stderr)
        return 2
    svc.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
