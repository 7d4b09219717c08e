"""The camera of every browser tab: follows the robot by default, or frames the whole walk.

Following keeps the user's own view (orbit angle, zoom): only the look-at point moves, and the camera
moves with it by the same amount, eased (time constant FOLLOW_TAU) so the view glides instead of
jumping each frame. The point followed is put at the centre of the part of the page the panels do not
cover (the control panel floating on the right, the status strip at the bottom), so a
walk never disappears behind a panel. viser gives each client's camera (position, orientation in
OpenCV convention: x right, y down, z forward; vertical field of view; image size) on the server.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import viser

from tuner import quaternion

FOLLOW_TAU = 0.35
"""Easing time constant of the follow; s."""
FOLLOW_PERIOD = 0.1
"""Minimum wall time between two camera updates per tab; s."""
FREE_CENTRE = (0.28, 0.45)
"""Where the followed point is put, as fractions of the 3D view's width and height (from its top
left). The view starts right of the docked plots panel; the control panel floats over its right
~430 px and the status strip over its bottom ~90 px: measured at 1280×720, 1400×900 and 1600×1000 the
uncovered part's centre is at 0.25–0.32 of the width, about 0.45 of the height. (The server knows the
view's render size, not its CSS size, so the cover is expressed as fractions.)"""
FREE_SIZE = (0.45, 0.85)
"""The uncovered part's size, as fractions of the view's width and height (for framing the walk)."""
FRAME_MARGIN = 1.25
"""How much room 'frame the whole walk' leaves around the walk; × its extent."""


def free_centre_offset(width: float, height: float) -> tuple[float, float]:
    """Pixels from the image centre to the centre of the uncovered region (right, down)."""
    return (FREE_CENTRE[0] - 0.5) * width, (FREE_CENTRE[1] - 0.5) * height


def project(camera, point: np.ndarray) -> tuple[float, float] | None:
    """Pixel (x right, y down) of the 3D view's image where a client's camera sees a world point;
    None if behind it."""
    rotation = quaternion.to_matrix(np.asarray(camera.wxyz, float))
    p = rotation.T @ (np.asarray(point, float) - np.asarray(camera.position, float))
    if p[2] <= 1e-6:
        return None
    height, width = float(camera.image_height), float(camera.image_width)
    focal = (height / 2) / math.tan(camera.fov / 2)
    return width / 2 + focal * p[0] / p[2], height / 2 + focal * p[1] / p[2]


class CameraFollow:
    """Per-tab camera control: ``follow(client_id, point)`` sets the point a tab follows (each frame it
    draws); a thread eases every following tab's view towards its point at 1/FOLLOW_PERIOD Hz, so the
    view also settles after a seek while paused; ``frame_walk(client, lo, hi)`` shows a whole walk."""

    def __init__(self, server: viser.ViserServer, offset: np.ndarray) -> None:
        """``offset``: camera position minus look-at point of the view a tab starts with (the theme's)."""
        self._server = server
        self._offset = np.asarray(offset, float)
        self._lock = threading.Lock()
        self._targets: dict[int, np.ndarray] = {}
        self._fixed: set[int] = set()
        """Tabs whose view stays put (following off)."""
        self._seen: set[int] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="camera-follow", daemon=True)
        self._thread.start()

    def follow(self, client_id: int, point: np.ndarray) -> None:
        """The point (world, m) to keep at the centre of the uncovered part of tab ``client_id``'s view."""
        with self._lock:
            self._targets[client_id] = np.array(point, float)

    def set_following(self, client_id: int, on: bool) -> None:
        with self._lock:
            (self._fixed.discard if on else self._fixed.add)(client_id)

    def following(self, client_id: int) -> bool:
        with self._lock:
            return client_id not in self._fixed

    def forget(self, client_id: int) -> None:
        """A tab closed."""
        with self._lock:
            self._targets.pop(client_id, None)
            self._fixed.discard(client_id)
            self._seen.discard(client_id)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _loop(self) -> None:
        ease = 1.0 - math.exp(-FOLLOW_PERIOD / FOLLOW_TAU)
        while not self._stop.wait(FOLLOW_PERIOD):
            with self._lock:
                targets = {k: v for k, v in self._targets.items() if k not in self._fixed}
            for client in self._server.get_clients().values():
                target = targets.get(client.client_id)
                camera = _reported(client)
                if target is None or camera is None:
                    continue
                try:
                    # a new tab reports viser's default camera, not the theme's initial view it
                    # shows: give it the theme's view of the target, then follow with its own view
                    if client.client_id not in self._seen:
                        self._seen.add(client.client_id)
                        with client.atomic():  # position first: setting it also moves the look-at
                            camera.position = target + self._offset
                            camera.look_at = target
                    _move(camera, target, ease)
                except Exception:  # this tab closed mid-update; the others go on
                    continue

    def frame_walk(self, client: viser.ClientHandle, lo: np.ndarray, hi: np.ndarray) -> None:
        """Turn following off in ``client``'s tab and show the box [lo, hi] (world, m) whole in it."""
        self.set_following(client.client_id, False)
        camera = _reported(client)
        if camera is None:
            return
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        centre, radius = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
        position, look_at = np.asarray(camera.position, float), np.asarray(camera.look_at, float)
        back = position - look_at
        back /= max(float(np.linalg.norm(back)), 1e-9)
        # the half-angle the uncovered region spans, the tighter of its height and width
        tan_half = math.tan(camera.fov / 2)
        tan_v = tan_half * FREE_SIZE[1]
        tan_h = tan_half * camera.aspect * FREE_SIZE[0]
        half = math.atan(max(min(tan_v, tan_h), 0.05))
        distance = FRAME_MARGIN * radius / math.sin(half)
        with client.atomic():  # position first: setting it also moves the look-at point
            camera.position = centre + back * distance
            camera.look_at = centre
        _move(camera, centre, 1.0)


def _reported(client: viser.ClientHandle):
    """The tab's camera once the tab has reported it (size, field of view), else None."""
    camera = client.camera
    try:
        camera.image_height  # noqa: B018 - raises until the tab has reported its camera
    except AssertionError:
        return None
    return camera


def _move(camera, point: np.ndarray, ease: float) -> None:
    """Shift the camera (same orientation and distance) a fraction ``ease`` of the way to the view
    that puts ``point`` at the centre of the uncovered region."""
    position, look_at = np.asarray(camera.position, float), np.asarray(camera.look_at, float)
    rotation = quaternion.to_matrix(np.asarray(camera.wxyz, float))
    distance = float(np.linalg.norm(look_at - position))
    # the look-at point that puts `point` at the uncovered region's centre: shifted in the
    # camera's image plane by the pixel offset, scaled to the distance
    dx, dy = free_centre_offset(float(camera.image_width), float(camera.image_height))
    per_pixel = 2 * math.tan(camera.fov / 2) * distance / float(camera.image_height)
    target = point - rotation[:, 0] * dx * per_pixel - rotation[:, 1] * dy * per_pixel
    shift = ease * (target - look_at)
    if float(np.linalg.norm(shift)) < 1e-4:
        return
    camera.position = position + shift  # viser moves the look-at point with it: same orientation
