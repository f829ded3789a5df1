"""``pcground annotate``: the paper's flood annotation tool, served on 127.0.0.1."""

from __future__ import annotations

import argparse

from ._common import CLIError, user_errors


def add_parsers(sub) -> None:
    s = sub.add_parser("annotate", help="semi-automatic ground annotation in the browser")
    s.add_argument("file", help="the point-cloud file to annotate")
    s.add_argument("--labels", default=None, help="start from these labels (int8 .npy, e.g. "
                                                  "from 'pcground label')")
    s.add_argument("--out", "-o", required=True, help="labels file to save (int8 .npy)")
    s.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (0: any free)")
    s.add_argument("--sensor", default="auto",
                   help="profile for ring recovery (default auto: detected)")
    s.add_argument("--t1", type=float, default=0.03, help="height step to the previous point, m")
    s.add_argument("--t2", type=float, default=0.07, help="height difference to the seed, m")
    s.add_argument("--max-gap", type=float, default=1.0, help="3-D gap along the ring, m")
    s.add_argument("--xyz-only", action="store_const", const=True, default=None)
    s.add_argument("--open", action="store_true", help="open the page in the default browser")
    s.set_defaults(func=cmd_annotate)


def cmd_annotate(args: argparse.Namespace) -> int:
    from ..annotate_server import AnnotationSession, make_server

    if not 0 <= args.port <= 65535:
        raise CLIError(f"--port {args.port}: a port is 0 (any free one) to 65535")
    with user_errors():
        session = AnnotationSession(args.file, args.out, labels=args.labels, sensor=args.sensor,
                                    xyz_only=args.xyz_only, t1=args.t1, t2=args.t2,
                                    max_gap=args.max_gap)
    server = make_server(session, args.port)
    url = f"http://127.0.0.1:{server.server_address[1]}/"
    print(f"annotating {args.file} ({len(session.cloud)} points): open {url} "
          f"(labels are saved to {args.out}); Ctrl-C to stop", flush=True)
    if args.open:
        import webbrowser

        webbrowser.open(url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0
