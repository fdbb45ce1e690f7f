"""Small shared helpers for the tests (scene text builders)."""

from warpmag.scene import parse_scene

BASE = """
[simulation]
dt = {dt}
steps = 100
linear_drag = {lin}
angular_drag = {ang}

[plate]
size = [0.02, 0.02]

[particles]
count = 0

[[particles.shapes]]
a = 0.5e-3
b = 0.2e-3
c = 0.1e-3

[physics]
gravity = {gravity}
plate = {plate}
drag = {drag}
magnetism = false
contacts = {contacts}
"""


def make_scene(dt=5e-6, lin=0.0, ang=0.0, gravity=True, plate=True, drag=False, contacts=True, extra=""):
    """A scene with no sources built from keyword switches (TOML booleans in lower case)."""
    text = BASE.format(dt=dt, lin=lin, ang=ang, gravity=str(gravity).lower(), plate=str(plate).lower(), drag=str(drag).lower(), contacts=str(contacts).lower()) + extra
    return parse_scene(text, path="<test>")
