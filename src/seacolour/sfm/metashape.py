"""Agisoft Metashape camera exports (``cameras.xml``) as COLMAP-convention views.

Frames and units
----------------
Metashape stores, per aligned camera, a ``camera -> chunk-internal`` transform (4x4,
row-major; camera axes x right, y down, z forward, as in COLMAP), optionally preceded by the
transform of the camera's *component* (Metashape 2.x: ``internal = component . camera``), and
per chunk an optional similarity ``<transform>`` (rotation, translation, scale) from internal
coordinates to the chunk's world frame (its ``<reference>`` coordinate system; geocentric
for geographic systems). :func:`read_metashape` gives the views in both frames:

* ``views``: world frame (chunk transform applied). Metric when the chunk has a transform
  (it was referenced with markers, scale bars or camera positions). Export the mesh with a
  *local* (Cartesian, metres) or *geocentric* coordinate system to match; a mesh exported in
  a projected system (e.g. UTM) or geographic degrees is in neither frame and is refused.
* ``internal_views``: chunk-internal frame, where a mesh exported in "internal"/unreferenced
  coordinates lives; distances there times ``scale`` are world units.

:func:`seacolour.ranges.compute_ranges` tries both and keeps the one the mesh agrees with.

Calibration
-----------
Metashape's frame model (Agisoft manual, Appendix C) maps a camera-frame point to
``u = w/2 + cx + x'(f + b1) + y' b2``, ``v = h/2 + cy + y' f`` with Brown distortion whose
tangential terms are ``x' = x·radial + p1(r² + 2x²) + 2 p2 x y`` (p1 and p2 swapped relative
to OpenCV/COLMAP), pixel (0, 0) at the top-left *corner* of the image as in COLMAP. It maps
exactly to COLMAP ``PINHOLE``/``OPENCV``/``FULL_OPENCV`` (fisheye sensors to
``OPENCV_FISHEYE``); calibrations using skew ``b2``, ``k4`` (frame), ``p3``/``p4``, or
spherical/cylindrical/RPC sensors have no COLMAP equivalent and raise an error.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from seacolour.errors import SeacolourError
from seacolour.sfm.model import Camera, View
from seacolour.survey.io import SurveyError, write_bytes_atomic


@dataclass(frozen=True)
class MetashapeChunk:
    """The aligned cameras of one Metashape chunk.

    Attributes
    ----------
    path : Path
        The ``cameras.xml`` read.
    label : str
        The chunk's label.
    views : list of View
        Aligned cameras in the chunk's world frame (the same as ``internal_views`` when the
        chunk has no transform); names are the camera labels.
    internal_views : list of View or None
        The same cameras in chunk-internal coordinates; ``None`` without a chunk transform.
    scale : float
        World units per internal unit (the chunk transform's scale; 1 without one).
    metric : bool
        The chunk has a transform, so ``views`` are in its reference system's units (metres
        for local and geocentric systems).
    crs : str or None
        The chunk's ``<reference>`` (WKT), if any.
    not_aligned : list of str
        Labels of cameras without a transform (not aligned): no range maps for them.
    """

    path: Path
    label: str
    views: list[View] = field(repr=False)
    internal_views: list[View] | None = field(repr=False)
    scale: float
    metric: bool
    crs: str | None
    not_aligned: list[str]


Similarity = tuple[np.ndarray, np.ndarray, float]  # (R (3, 3), t (3,), s): x -> s R x + t


def _floats(path: Path, text: str | None, count: int, what: str) -> np.ndarray:
    try:
        values = np.array([float(x) for x in (text or "").split()])
    except ValueError:
        values = np.zeros(0)
    if len(values) != count:
        raise SurveyError(f"{path}: {what} must hold {count} numbers, got {text!r}")
    return values


def _orthonormal(rotation: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(rotation)
    r = u @ vt
    if np.linalg.det(r) < 0:
        raise SeacolourError("not a rotation")
    return r


def _similarity(path: Path, node: ET.Element | None, what: str) -> Similarity | None:
    """A ``<transform>`` element: rotation/translation/scale children, or a 4x4 matrix."""
    if node is None:
        return None
    matrix = node.find("matrix")
    try:
        if matrix is not None:
            m = _floats(path, matrix.text, 16, f"{what} matrix").reshape(4, 4)
            scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
            return _orthonormal(m[:3, :3] / scale), m[:3, 3], scale
        rot = node.find("rotation")
        rotation = (np.eye(3) if rot is None
                    else _floats(path, rot.text, 9, f"{what} rotation").reshape(3, 3))
        tr = node.find("translation")
        translation = np.zeros(3) if tr is None else _floats(path, tr.text, 3,
                                                             f"{what} translation")
        sc = node.find("scale")
        scale = 1.0 if sc is None else float(_floats(path, sc.text, 1, f"{what} scale")[0])
        if not np.isfinite(scale) or scale <= 0:
            raise SeacolourError("scale must be positive")
        return _orthonormal(rotation), translation, scale
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise SurveyError(f"{path}: invalid {what} ({exc})") from None


def _calibration_camera(path: Path, sensor: ET.Element) -> Camera:
    """COLMAP camera of a ``<sensor>`` (its adjusted calibration, else initial)."""
    label = sensor.get("label") or sensor.get("id")
    calibs = sensor.findall("calibration")
    calib = next((c for c in calibs if c.get("class") == "adjusted"),
                 next((c for c in calibs if c.get("class") == "initial"),
                      calibs[0] if calibs else None))
    if calib is None:
        raise SurveyError(f"{path}: sensor {label!r} has no calibration")
    kind = calib.get("type") or sensor.get("type") or "frame"
    res = calib.find("resolution")
    if res is None:
        res = sensor.find("resolution")
    try:
        width, height = int(res.get("width")), int(res.get("height"))
    except (AttributeError, TypeError, ValueError):
        raise SurveyError(f"{path}: sensor {label!r} has no valid <resolution>") from None

    def value(name: str) -> float:
        node = calib.find(name)
        if node is None:
            return 0.0
        try:
            return float(node.text)
        except (TypeError, ValueError):
            raise SurveyError(f"{path}: sensor {label!r}: <{name}> is not a number") from None

    if calib.find("f") is None:
        detail = (" (PhotoScan < 1.2 fx/fy format; re-export from a recent version)"
                  if calib.find("fx") is not None else "")
        raise SurveyError(f"{path}: sensor {label!r} calibration has no <f>{detail}")
    f, b1, b2 = value("f"), value("b1"), value("b2")
    fx, fy = f + b1, f
    cx, cy = width / 2 + value("cx"), height / 2 + value("cy")
    k1, k2, k3, k4 = (value(k) for k in ("k1", "k2", "k3", "k4"))
    p1, p2, p3, p4 = (value(p) for p in ("p1", "p2", "p3", "p4"))
    unsupported = [name for name, v in (("b2 (skew)", b2 / max(abs(f), 1.0)), ("p3", p3),
                                        ("p4", p4)) if abs(v) > 1e-12]
    if kind == "frame":
        if k4 != 0:
            unsupported.append("k4")
        if unsupported:
            raise SurveyError(f"{path}: sensor {label!r}: unsupported camera model: "
                              f"{', '.join(unsupported)} have no COLMAP equivalent; fix "
                              "them to 0 in Metashape's calibration and re-optimise")
        # Metashape's p1 multiplies (r² + 2x²): OpenCV's p2, and vice versa.
        if k1 == k2 == k3 == p1 == p2 == 0:
            return Camera("PINHOLE", width, height, (fx, fy, cx, cy))
        if k3 == 0:
            return Camera("OPENCV", width, height, (fx, fy, cx, cy, k1, k2, p2, p1))
        return Camera("FULL_OPENCV", width, height,
                      (fx, fy, cx, cy, k1, k2, p2, p1, k3, 0.0, 0.0, 0.0))
    if kind == "fisheye":
        if p1 or p2:
            unsupported.append("p1/p2 on a fisheye")
        if unsupported:
            raise SurveyError(f"{path}: sensor {label!r}: unsupported camera model: "
                              f"{', '.join(unsupported)} have no COLMAP equivalent")
        return Camera("OPENCV_FISHEYE", width, height, (fx, fy, cx, cy, k1, k2, k3, k4))
    raise SurveyError(f"{path}: sensor {label!r}: unsupported camera model {kind!r} "
                      "(frame and fisheye sensors are supported)")


def _view(label: str, camera: Camera, rotation: np.ndarray, centre: np.ndarray) -> View:
    """View from a ``world_from_cam`` rotation and the camera centre."""
    cam_from_world = rotation.T
    return View(label, camera, cam_from_world, -cam_from_world @ centre)


def read_metashape(path: str | os.PathLike, *, chunk: str | None = None) -> MetashapeChunk:
    """Read the aligned cameras of a Metashape ``cameras.xml`` (File > Export > Cameras).

    Parameters
    ----------
    path : path-like
        The XML file.
    chunk : str, optional
        Label of the chunk to read when the file holds several.

    Returns
    -------
    MetashapeChunk

    Raises
    ------
    SurveyError
        Unreadable XML, no or ambiguous chunk, no aligned camera, or an unsupported sensor.
    """
    path = Path(path)
    if not path.is_file():
        raise SurveyError(f"{path}: no such file")
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise SurveyError(f"{path}: not a readable Metashape cameras.xml ({exc})") from None
    chunks = [root] if root.tag == "chunk" else root.findall("chunk")
    if chunk is not None:
        chunks = [c for c in chunks if c.get("label") == chunk]
    if not chunks:
        raise SurveyError(f"{path}: no chunk{'' if chunk is None else f' {chunk!r}'} "
                          "(expected <document><chunk>... as exported by Metashape)")
    if len(chunks) > 1:
        labels = ", ".join(repr(c.get("label")) for c in chunks)
        raise SurveyError(f"{path}: {len(chunks)} chunks ({labels}); choose one")
    node = chunks[0]
    label = node.get("label") or "chunk"
    sensor_nodes: dict[str | None, ET.Element] = {}
    sensors = node.find("sensors")
    for sensor in [] if sensors is None else sensors.findall("sensor"):
        sensor_nodes[sensor.get("id")] = sensor
    components: dict[str | None, Similarity | None] = {}
    comps = node.find("components")
    for comp in [] if comps is None else comps.findall("component"):
        components[comp.get("id")] = _similarity(path, comp.find("transform"),
                                                 f"component {comp.get('id')} transform")
    chunk_tf = _similarity(path, node.find("transform"), "chunk transform")
    parsed: dict[str | None, Camera] = {}
    internal: list[tuple[str, Camera, np.ndarray, np.ndarray]] = []
    not_aligned: list[str] = []
    cams = node.find("cameras")
    entries = [] if cams is None else cams.iter("camera")
    for cam in entries:
        name = cam.get("label") or f"camera_{cam.get('id')}"
        tf = cam.find("transform")
        if tf is None or not (tf.text or "").strip():
            not_aligned.append(name)
            continue
        sensor_id = cam.get("sensor_id")
        if sensor_id not in sensor_nodes:
            raise SurveyError(f"{path}: camera {name!r} refers to unknown sensor {sensor_id!r}")
        if sensor_id not in parsed:
            parsed[sensor_id] = _calibration_camera(path, sensor_nodes[sensor_id])
        m = _floats(path, tf.text, 16, f"camera {name!r} transform").reshape(4, 4)
        try:
            rotation = _orthonormal(m[:3, :3])
        except (ValueError, np.linalg.LinAlgError):
            raise SurveyError(f"{path}: camera {name!r} transform is not a rotation") from None
        centre = m[:3, 3]
        comp = components.get(cam.get("component_id"))
        if comp is not None:
            r, t, s = comp
            rotation, centre = r @ rotation, s * r @ centre + t
        internal.append((name, parsed[sensor_id], rotation, centre))
    if not internal:
        raise SurveyError(f"{path}: chunk {label!r} has no aligned cameras"
                          + (f" ({len(not_aligned)} not aligned)" if not_aligned else ""))
    internal_views = [_view(n, c, r, t) for n, c, r, t in internal]
    if chunk_tf is None:
        views, internal_out, scale = internal_views, None, 1.0
    else:
        r, t, scale = chunk_tf
        views = [_view(n, c, r @ rot, scale * r @ ctr + t) for n, c, rot, ctr in internal]
        internal_out = internal_views
    ref = node.find("reference")
    crs = ref.text.strip() if ref is not None and ref.text and ref.text.strip() else None
    return MetashapeChunk(path, label, views, internal_out, float(scale), chunk_tf is not None,
                          crs, not_aligned)


# --------------------------------------------------------------------------------------------
# Export (for tests and for handing COLMAP-convention cameras to Metashape users)

LOCAL_CRS = ('LOCAL_CS["Local Coordinates (m)",LOCAL_DATUM["Local Datum",0],'
             'UNIT["metre",1,AUTHORITY["EPSG","9001"]]]')


def _calibration_xml(camera: Camera) -> tuple[str, dict[str, float]]:
    """Metashape sensor type and calibration values of a COLMAP camera."""
    w, h, p = camera.width, camera.height, camera.params
    model = camera.model
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist = {"k1": p[3] if len(p) > 3 else 0.0, "k2": p[4] if len(p) > 4 else 0.0}
        kind = "frame"
    elif model in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
        fx, fy, cx, cy = p[:4]
        dist = {}
        if len(p) > 4:
            dist = {"k1": p[4], "k2": p[5], "p1": p[7], "p2": p[6]}
        if model == "FULL_OPENCV":
            if any(p[9:12]):
                raise SeacolourError(f"camera model {model} with rational terms k4..k6 has no "
                                     "Metashape equivalent")
            dist["k3"] = p[8]
        kind = "frame"
    elif model == "OPENCV_FISHEYE":
        fx, fy, cx, cy = p[:4]
        dist = dict(zip(("k1", "k2", "k3", "k4"), p[4:8], strict=True))
        kind = "fisheye"
    else:
        raise SeacolourError(f"camera model {model} has no Metashape equivalent")
    values = {"f": fy, "cx": cx - w / 2, "cy": cy - h / 2, "b1": fx - fy, **dist}
    return kind, values


def _similarity_xml(parent: ET.Element, tf: Similarity) -> None:
    r, t, s = tf
    node = ET.SubElement(parent, "transform")
    ET.SubElement(node, "rotation", locked="true").text = " ".join(repr(float(x))
                                                                   for x in r.ravel())
    ET.SubElement(node, "translation", locked="true").text = " ".join(repr(float(x)) for x in t)
    ET.SubElement(node, "scale", locked="true").text = repr(float(s))


def _inverse(tf: Similarity, rotation: np.ndarray, centre: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    r, t, s = tf
    return r.T @ rotation, r.T @ (centre - t) / s


def write_metashape(path: str | os.PathLike, views: list[View], *,
                    chunk_transform: Similarity | None = None,
                    component_transform: Similarity | None = None,
                    not_aligned: list[str] = (), label: str = "Chunk 1",
                    crs: str | None = LOCAL_CRS) -> Path:
    """Write views as a Metashape ``cameras.xml`` (the format :func:`read_metashape` reads).

    Parameters
    ----------
    path : path-like
        Destination file (written atomically).
    views : list of View
        Cameras in the world frame; labels are the image stems.
    chunk_transform : (R, t, s), optional
        The chunk's internal -> world similarity ``x -> s R x + t``; the camera transforms
        are written in internal coordinates. ``None`` writes no chunk transform (an
        unreferenced chunk: internal = world).
    component_transform : (R, t, s), optional
        A Metashape 2.x component transform (component -> internal), all cameras in it.
    not_aligned : list of str
        Extra camera labels written without a transform (not aligned).
    label : str
        Chunk label.
    crs : str or None
        The ``<reference>`` WKT (default: Metashape's local metric system).

    Returns
    -------
    pathlib.Path
    """
    doc = ET.Element("document", version="2.0.0" if component_transform else "1.5.0")
    chunk = ET.SubElement(doc, "chunk", label=label, enabled="true")
    sensors = ET.SubElement(chunk, "sensors")
    sensor_ids: dict[Camera, int] = {}
    for view in views:
        if view.camera in sensor_ids:
            continue
        sid = len(sensor_ids)
        sensor_ids[view.camera] = sid
        kind, values = _calibration_xml(view.camera)
        sensor = ET.SubElement(sensors, "sensor", id=str(sid), label=f"sensor {sid}", type=kind)
        size = {"width": str(view.camera.width), "height": str(view.camera.height)}
        ET.SubElement(sensor, "resolution", **size)
        ET.SubElement(sensor, "property", name="layer_index", value="0")
        calib = ET.SubElement(sensor, "calibration", type=kind, **{"class": "adjusted"})
        ET.SubElement(calib, "resolution", **size)
        for key in ("f", "cx", "cy", "b1", "b2", "k1", "k2", "k3", "k4", "p1", "p2"):
            if key in values and (values[key] != 0 or key in ("f", "cx", "cy")):
                ET.SubElement(calib, key).text = repr(float(values[key]))
    sensors.set("next_id", str(len(sensor_ids)))
    if component_transform is not None:
        comps = ET.SubElement(chunk, "components", next_id="1", active_id="0")
        comp = ET.SubElement(comps, "component", id="0", label="Component 1")
        _similarity_xml(comp, component_transform)
        ET.SubElement(ET.SubElement(comp, "partition"), "camera_ids").text = " ".join(
            str(i) for i in range(len(views)))
    cameras = ET.SubElement(chunk, "cameras", next_id=str(len(views) + len(not_aligned)))
    for index, view in enumerate(views):
        rotation, centre = view.rotation.T, view.centre  # world_from_cam, centre
        if chunk_transform is not None:
            rotation, centre = _inverse(chunk_transform, rotation, centre)
        if component_transform is not None:
            rotation, centre = _inverse(component_transform, rotation, centre)
        attrs = {"id": str(index), "sensor_id": str(sensor_ids[view.camera]),
                 "label": view.stem}
        if component_transform is not None:
            attrs["component_id"] = "0"
        cam = ET.SubElement(cameras, "camera", **attrs)
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rotation, centre
        ET.SubElement(cam, "transform").text = " ".join(repr(float(x)) for x in m.ravel())
    for offset, name in enumerate(not_aligned):
        ET.SubElement(cameras, "camera", id=str(len(views) + offset), sensor_id="0",
                      label=name)
    if crs is not None:
        ET.SubElement(chunk, "reference").text = crs
    if chunk_transform is not None:
        _similarity_xml(chunk, chunk_transform)
    ET.indent(doc)
    data = ET.tostring(doc, encoding="UTF-8", xml_declaration=True) + b"\n"
    return write_bytes_atomic(path, data)
