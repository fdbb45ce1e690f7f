"""The interactive browser viewer (``warpmag view``): a local web server and a WebGL2 page.

``server.ViewerServer`` serves one trajectory (``frames.Trajectory``) on 127.0.0.1; the page in
``static/`` draws every filing as an instanced quad whose fragment shader ray-casts the
ellipsoid (Klein & Ertl, section 4), with the offline renderer's camera, light and colours.
See docs/viewer.md.
"""

from .frames import Trajectory, ViewerError, decode_frame, encode_frame, field_lines
from .server import ViewerServer, start_in_thread

__all__ = ["Trajectory", "ViewerError", "ViewerServer", "decode_frame", "encode_frame", "field_lines", "start_in_thread"]
