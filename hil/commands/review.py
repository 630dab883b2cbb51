"""Open a log in Rerun: x1, x_hat1 and y_d; x2 and x_hat2; u and u_a; theta_f and theta_g; the
observer error; loop lateness and compute time; fault events as markers; on the timelines
`cycle` and `time`.

  hil review FILE.mcap                  convert to FILE.rrd beside the log, open the native viewer
  hil review FILE.mcap --save OUT.rrd   convert to OUT.rrd only (open later: rerun OUT.rrd)
  hil review FILE.mcap --web            convert to FILE.rrd (or --save OUT.rrd), then serve the web
                                        viewer on http://127.0.0.1:9090 until Ctrl-C
  hil review FILE.mcap --connect URL    stream into a running viewer (rerun+http://127.0.0.1:9876/proxy)

The conversion streams: batches of cycles, one send_columns per entity, bounded memory.
--every N keeps every N-th cycle of the plotted series (markers keep every fault).
--screenshot PNG writes a picture of the default view with the headless viewer.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

HELP = "convert a log to a Rerun recording with the bench's default blueprint and open it"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="FILE.mcap")
    p.add_argument("--save", metavar="OUT.rrd", help="write the recording to OUT.rrd (and open no viewer "
                   "unless --web)")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 until Ctrl-C")
    p.add_argument("--web-port", type=int, default=9090, metavar="PORT", help="web viewer port (default 9090)")
    p.add_argument("--grpc-port", type=int, default=9876, metavar="PORT", help="viewer gRPC port (default 9876)")
    p.add_argument("--connect", metavar="URL", help="stream into a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--every", type=int, default=1, metavar="N", help="keep every N-th cycle of the series (default 1)")
    p.add_argument("--screenshot", metavar="PNG", help="also write a screenshot of the default view (headless viewer)")
    p.add_argument("--recover", action="store_true", help="read a log that was not finalised")


def run(args: argparse.Namespace) -> int:
    from hil.errors import HilError
    from logs.review import Viewer, convert, have_display, screenshot, serve_web

    if args.every < 1:
        raise HilError(f"--every must be >= 1, got {args.every}")
    if args.connect:
        import rerun as rr

        from logs.reader import open_log
        from logs.review import default_blueprint
        rec = rr.RecordingStream("hil")
        with open_log(args.log, recover=args.recover) as lf:
            bp = default_blueprint(lf)
        rec.connect_grpc(args.connect, default_blueprint=bp)
        st = convert(args.log, None, recover=args.recover, every=args.every, recording=rec)
        rec.flush()
        print(f"sent {st.sent} of {st.cycles} cycles to {args.connect} in {st.seconds:.2f} s")
        return 0
    if not args.save and not args.web and not have_display():
        raise HilError("no display for the native viewer: use --save OUT.rrd, or --web (served on 127.0.0.1)")
    out = args.save or str(Path(args.log).with_suffix(".rrd"))
    from hil.commands._paths import output_file
    output_file(out, "--save")
    if args.screenshot:
        output_file(args.screenshot, "--screenshot")
    st = convert(args.log, out, recover=args.recover, every=args.every)
    print(f"converted {st.cycles} cycles ({st.sent} plotted, {st.events} events) in {st.seconds:.2f} s "
          f"-> {out} ({st.rrd_bytes / 1e6:.1f} MB)", flush=True)
    if args.screenshot:
        screenshot(out, args.screenshot)
        print(f"screenshot {args.screenshot}")
    if args.web:
        from hil.signals import stop_on_signals
        with stop_on_signals():                  # SIGTERM too ends the viewer we started
            v, url = serve_web(out, web_port=args.web_port, grpc_port=args.grpc_port)
            print(f"web viewer at {url}  (Ctrl-C to stop)", flush=True)
            try:
                while v.proc.poll() is None:
                    time.sleep(0.5)
            except KeyboardInterrupt:
                pass
            finally:
                v.stop()
        return 0
    if not args.save:
        v = Viewer([out], detach=True)
        print(f"viewer started (pid {v.pid})")
    return 0
