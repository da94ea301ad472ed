"""An Open3D viewport inside a Qt widget: point clouds and meshes, orbit/pan/zoom by mouse.

Open3D's legacy ``Visualizer`` renders into a hidden window (GLFW/GLX under X11, Mesa's
EGL offscreen context where no display exists, e.g. ``QT_QPA_PLATFORM=offscreen``); each
frame is read back with ``capture_screen_float_buffer`` and painted as a QImage scaled
to the widget. On this class of CPU-only machine that costs ~30 ms a frame at 640×480.
Where neither EGL nor GLX works, ``create_window`` returns False (no exception): the
widget then shows :attr:`unavailable_reason` instead of a picture and every call is a no-op.

The Visualizer's GL context belongs to the GUI thread: call this widget from it only.
Geometry is given in metres; point clouds in the depth-camera frame (x right, y down,
z forward), which the default view looks at from the camera's own position.
"""

from __future__ import annotations

import logging

import numpy as np
from PySide6.QtCore import QPointF, QRect, Qt, Signal
from PySide6.QtGui import QColor, QImage, QMouseEvent, QPainter, QWheelEvent
from PySide6.QtWidgets import QSizePolicy, QWidget

log = logging.getLogger(__name__)

RENDER_SIZE = (640, 480)
"""Width, height of Open3D's render target in pixels (the picture is scaled to the widget)."""
BACKGROUND = (0.13, 0.14, 0.16)
UNAVAILABLE = ("The 3D viewport is off: Open3D could not create an OpenGL context (no EGL or GLX). "
               "Install Mesa's EGL and GL drivers (Debian: libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri).")
# ViewControl.rotate/translate take a drag in render-target pixels (rotate: 0.003 rad
# per pixel); scale takes wheel steps. One mouse pixel is one drag pixel, one notch one step.
_O3D_ROTATE_PER_PIXEL = 1.0
_ZOOM_PER_WHEEL_STEP = 1.0


def _create_visualizer(width: int, height: int):
    """An Open3D legacy Visualizer with a hidden window, or None when no GL context exists."""
    import open3d as o3d

    visualizer = o3d.visualization.Visualizer()
    if not visualizer.create_window(window_name="PINA Studio viewport", width=width, height=height, visible=False):
        return None
    return visualizer


class Open3DViewport(QWidget):
    """A QWidget showing one Open3D scene: the latest point cloud and/or mesh.

    API: :meth:`show_point_cloud`, :meth:`show_mesh`, :meth:`clear`, :meth:`set_wireframe`,
    :meth:`reset_view`, :meth:`rendered_image`. Mouse: left drag orbits, right or middle
    drag (or shift+left) pans, the wheel zooms. ``rendered`` fires after every new picture.
    """

    rendered = Signal()

    def __init__(self, parent: QWidget | None = None, render_size: tuple[int, int] = RENDER_SIZE) -> None:
        super().__init__(parent)
        self.setMinimumSize(320, 240)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.setMouseTracking(False)
        self._render_size = render_size
        self._image: QImage | None = None
        self._pixels: np.ndarray | None = None
        self._cloud = None
        self._mesh = None
        self._needs_view_reset = True
        self._drag_from: QPointF | None = None
        self._visualizer = _create_visualizer(*render_size)
        self.unavailable_reason = "" if self._visualizer is not None else UNAVAILABLE
        if self._visualizer is None:
            log.warning(UNAVAILABLE)
        else:
            self._configure_render_options()

    # ------------------------------------------------------------------ state
    @property
    def available(self) -> bool:
        """False where Open3D found no OpenGL context; the widget then shows a message."""
        return self._visualizer is not None

    def _configure_render_options(self) -> None:
        options = self._visualizer.get_render_option()
        options.background_color = np.array(BACKGROUND)
        options.light_on = True
        options.point_size = 2.0
        options.mesh_show_back_face = True

    # ------------------------------------------------------------------ content
    def show_point_cloud(self, points: np.ndarray, colors: np.ndarray | None = None,
                         normals: np.ndarray | None = None) -> None:
        """Show ``points`` ((N, 3) metres) with ``colors`` ((N, 3) uint8 RGB or floats in 0..1)
        and optional ``normals`` ((N, 3), lit shading), replacing the previous cloud."""
        if not self.available:
            return
        import open3d as o3d

        cloud = self._cloud if self._cloud is not None else o3d.geometry.PointCloud()
        cloud.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64).reshape(-1, 3))
        cloud.colors = o3d.utility.Vector3dVector(_unit_colors(colors, len(points)))
        if normals is not None:
            cloud.normals = o3d.utility.Vector3dVector(np.nan_to_num(np.asarray(normals, np.float64)))
        self._put(cloud, "_cloud")

    def show_mesh(self, vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray | None = None) -> None:
        """Show a triangle mesh (``vertices`` (V, 3) metres, ``faces`` (F, 3) indices,
        optional ``vertex_colors`` (V, 3)), lit with smooth vertex normals."""
        if not self.available:
            return
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                         o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
        mesh.compute_vertex_normals()
        if vertex_colors is not None:
            mesh.vertex_colors = o3d.utility.Vector3dVector(_unit_colors(vertex_colors, len(vertices)))
        else:
            mesh.paint_uniform_color((0.75, 0.72, 0.68))
        if self._mesh is not None:
            self._visualizer.remove_geometry(self._mesh, reset_bounding_box=False)
            self._mesh = None
        self._put(mesh, "_mesh")

    def show_trimesh(self, mesh) -> None:
        """Show a ``trimesh.Trimesh`` (its vertex colours when it has them)."""
        colors = None
        visual = getattr(mesh, "visual", None)
        if visual is not None and getattr(visual, "kind", None) == "vertex":
            colors = np.asarray(visual.vertex_colors)[:, :3]
        self.show_mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), colors)

    def clear(self) -> None:
        """Remove every geometry; the next one shown resets the view."""
        if not self.available:
            return
        self._visualizer.clear_geometries()
        self._cloud = self._mesh = None
        self._needs_view_reset = True
        self.render()

    def _put(self, geometry, attribute: str) -> None:
        if getattr(self, attribute) is None:
            self._visualizer.add_geometry(geometry, reset_bounding_box=self._needs_view_reset)
            setattr(self, attribute, geometry)
        else:
            self._visualizer.update_geometry(geometry)
        if self._needs_view_reset:
            self.reset_view()
        self.render()

    # ------------------------------------------------------------------ view
    def reset_view(self) -> None:
        """Look from the depth camera's position along +z, image-up (−y) up, at everything shown."""
        if not self.available:
            return
        self._visualizer.reset_view_point(True)
        control = self._visualizer.get_view_control()
        control.set_front((0.0, 0.0, -1.0))
        control.set_up((0.0, -1.0, 0.0))
        control.set_zoom(0.7)
        self._needs_view_reset = False
        self.render()

    def set_wireframe(self, on: bool) -> None:
        """Draw mesh edges over the shaded surface."""
        if not self.available:
            return
        self._visualizer.get_render_option().mesh_show_wireframe = bool(on)
        self.render()

    def set_point_size(self, pixels: float) -> None:
        if not self.available:
            return
        self._visualizer.get_render_option().point_size = float(pixels)
        self.render()

    def orbit(self, dx_px: float, dy_px: float) -> None:
        """Rotate the camera about the scene centre by a drag of (dx, dy) widget pixels."""
        if self.available:
            self._visualizer.get_view_control().rotate(dx_px * _O3D_ROTATE_PER_PIXEL, dy_px * _O3D_ROTATE_PER_PIXEL)
            self.render()

    def pan(self, dx_px: float, dy_px: float) -> None:
        """Move the camera sideways by a drag of (dx, dy) widget pixels."""
        if self.available:
            self._visualizer.get_view_control().translate(dx_px, dy_px)
            self.render()

    def zoom(self, steps: float) -> None:
        """Zoom in (positive ``steps``, wheel notches away from the user) or out."""
        if self.available:
            self._visualizer.get_view_control().scale(-steps * _ZOOM_PER_WHEEL_STEP)
            self.render()

    # ------------------------------------------------------------------ rendering
    def render(self) -> None:
        """Render the scene now and repaint the widget with the picture."""
        if not self.available:
            return
        self._visualizer.poll_events()
        self._visualizer.update_renderer()
        buffer = np.asarray(self._visualizer.capture_screen_float_buffer(do_render=True))
        self._pixels = np.ascontiguousarray((np.clip(buffer, 0.0, 1.0) * 255).astype(np.uint8))
        height, width, _ = self._pixels.shape
        self._image = QImage(self._pixels.data, width, height, 3 * width, QImage.Format.Format_RGB888)
        self.update()
        self.rendered.emit()

    def rendered_image(self) -> np.ndarray | None:
        """The last rendered picture, ``(H, W, 3)`` uint8 RGB, or None before the first."""
        return None if self._pixels is None else self._pixels.copy()

    def paintEvent(self, event) -> None:
        painter = QPainter(self)
        painter.fillRect(self.rect(), QColor.fromRgbF(*BACKGROUND))
        if self._image is None:
            painter.setPen(QColor(220, 220, 220))
            text = self.unavailable_reason or "The segmented person appears here when frames arrive."
            painter.drawText(self.rect().adjusted(16, 16, -16, -16), Qt.AlignmentFlag.AlignCenter | Qt.TextFlag.TextWordWrap, text)
        else:
            painter.drawImage(self._fit_rect(), self._image)
        painter.end()

    def _fit_rect(self) -> QRect:
        """The widget area the picture fills, keeping its aspect ratio, centred."""
        width, height = self._render_size
        scale = min(self.width() / width, self.height() / height)
        w, h = int(width * scale), int(height * scale)
        return QRect((self.width() - w) // 2, (self.height() - h) // 2, w, h)

    # ------------------------------------------------------------------ mouse
    def _render_pixels(self, delta: QPointF) -> tuple[float, float]:
        """A widget-pixel drag expressed in render-target pixels."""
        scale = self._render_size[0] / max(self._fit_rect().width(), 1)
        return delta.x() * scale, delta.y() * scale

    def mousePressEvent(self, event: QMouseEvent) -> None:
        self._drag_from = event.position()

    def mouseMoveEvent(self, event: QMouseEvent) -> None:
        if self._drag_from is None:
            return
        dx, dy = self._render_pixels(event.position() - self._drag_from)
        self._drag_from = event.position()
        panning = (event.buttons() & (Qt.MouseButton.RightButton | Qt.MouseButton.MiddleButton)
                   or event.modifiers() & Qt.KeyboardModifier.ShiftModifier)
        if panning:
            self.pan(dx, dy)
        else:
            self.orbit(dx, dy)

    def mouseReleaseEvent(self, event: QMouseEvent) -> None:
        self._drag_from = None

    def wheelEvent(self, event: QWheelEvent) -> None:
        self.zoom(event.angleDelta().y() / 120.0)

    def close_renderer(self) -> None:
        """Release Open3D's window and GL context (the window calls this when it closes)."""
        if self._visualizer is not None:
            self._visualizer.destroy_window()
            self._visualizer = None
            self.unavailable_reason = "The 3D viewport was closed."


def _unit_colors(colors: np.ndarray | None, count: int) -> np.ndarray:
    """``(N, 3)`` float64 colours in 0..1 from uint8 or float input (grey when None)."""
    if colors is None:
        return np.full((count, 3), 0.7)
    colors = np.asarray(colors)
    if colors.dtype == np.uint8:
        return colors[:, :3].astype(np.float64) / 255.0
    return np.clip(colors[:, :3].astype(np.float64), 0.0, 1.0)
