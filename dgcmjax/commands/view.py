"""An interactive 3D view of a grasp proposal in the browser.

    python -m dgcmjax.commands.view grasps.json [--host 127.0.0.1] [--port 8080]

``grasps.json`` is what ``python -m dgcmjax.commands.propose --json`` writes; the view reads the
query's depth and mask files and the experience database it names. It shows the query's point cloud,
the clustered grasps as grippers coloured by score, each transferred proposal with the input ROI
matched to its experience, and each experience's own view, ROI and grasp beside the query. The
command prints the URL and serves until Ctrl-C; on another machine, forward the port
(``ssh -L 8080:localhost:8080 HOST``) or pass ``--host 0.0.0.0``. Needs viser (``.[view]``).
"""

from __future__ import annotations

import argparse
import sys

from dgcmjax.viewer.server import DEFAULT_HOST, DEFAULT_PORT


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.commands.view",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "grasps", help="the JSON that python -m dgcmjax.commands.propose --json wrote"
    )
    parser.add_argument(
        "--host", default=DEFAULT_HOST, help=f"address to serve on ({DEFAULT_HOST})"
    )
    parser.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help=f"port ({DEFAULT_PORT}; 0: any free port)"
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)

    from dgcmjax.viewer.proposals import ViewInputError, load_proposal_view, show_proposals
    from dgcmjax.viewer.server import ViewerError, serve_forever, start_server

    try:
        view = load_proposal_view(args.grasps)
        server = start_server(args.host, args.port)
    except (ViewInputError, ViewerError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    show_proposals(server, view)
    serve_forever(server)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
