"""`python -m blarm_jax.view DIR`: serves a result folder on 127.0.0.1 and prints the address of its viewer page.

  python -m blarm_jax.view out/demo
  viewer: http://127.0.0.1:8000/viewer.html

The page (`viewer.html`, written by `python -m blarm_jax.infer`) also works opened from disk; the server is for
browsers or set-ups that do not open local files. It serves only that folder, only to this machine, until Ctrl-C.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import errno
import functools
import http.server
import os
import sys

from blarm_jax.errors import UserError, run_cli
from blarm_jax.io.viewer import VIEWER_NAME

HOST = "127.0.0.1"
DEFAULT_PORT = 8000


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
  extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map, ".glb": "model/gltf-binary",
                    ".js": "text/javascript", ".mp4": "video/mp4"}

  def log_message(self, format, *args):  # noqa: A002 - the base class's signature
    pass


def serve(folder: str, port: int = DEFAULT_PORT) -> http.server.ThreadingHTTPServer:
  """A server of `folder` on 127.0.0.1:`port` (0: any free port), not yet serving."""
  folder = os.path.abspath(folder)
  if not os.path.isdir(folder):
    raise UserError("no such folder" if not os.path.exists(folder) else "not a folder", folder)
  if not os.path.isfile(os.path.join(folder, VIEWER_NAME)):
    raise UserError(f"no {VIEWER_NAME} here (python -m blarm_jax.infer writes it with the viewer format, the "
                    "default)", folder)
  if not 0 <= port <= 65535:
    raise UserError(f"--port must be between 0 and 65535, got {port}")
  handler = functools.partial(_QuietHandler, directory=folder)
  try:
    return http.server.ThreadingHTTPServer((HOST, port), handler)
  except OSError as e:
    if e.errno == errno.EADDRINUSE:
      raise UserError(f"port {port} is in use (pass another --port, or 0 for any free one)") from None
    raise UserError(f"cannot listen on {HOST}:{port} ({e.strerror})") from None


def main(argv: Sequence[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m blarm_jax.view",
                              description="Serve a result folder of python -m blarm_jax.infer on 127.0.0.1 and "
                                          "print the address of its viewer page.")
  p.add_argument("folder", help="an output folder of python -m blarm_jax.infer (it holds viewer.html)")
  p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0: any free one)")
  args = p.parse_args(argv)
  server = serve(args.folder, args.port)
  print(f"viewer: http://{HOST}:{server.server_address[1]}/{VIEWER_NAME}  (Ctrl-C to stop)", flush=True)
  try:
    server.serve_forever()
  except KeyboardInterrupt:
    pass
  finally:
    server.server_close()
  return 0


if __name__ == "__main__":
  run_cli(main, sys.argv[1:])
