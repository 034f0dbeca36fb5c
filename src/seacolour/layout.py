"""Every file and folder name seacolour reads or writes, in one place.

Two folders have a fixed layout. A *survey folder* (the survey folder contract of
:mod:`seacolour.survey.contract`) holds the inputs and, under ``seacolour/``, the stages'
default outputs::

    SURVEY/
      images/            the images
      ranges/            their range maps (written by ``seacolour ranges``)
      sfm/               the COLMAP model (written by ``seacolour sfm``; seacolour.json: units)
      mesh.ply|mesh.obj  the surface model (``seacolour sfm`` writes mesh.ply)
      seacolour/         default outputs: model.npz, plots/, ranges.json and ranges-job.json

A *run folder* is what ``seacolour run`` writes (:func:`seacolour.pipeline.run_survey`)::

    OUT/
      .seacolour-run.json   the run's journal (its job and the stages it finished)
      model.npz             the fitted model
      images/               the corrected images (and correct's .seacolour-correct.json)
      compare/<mode>/       with --compare: the other modes' corrected images
      metrics.json          the consistency metrics of every image set
      plots/                the diagnostic plots
      consistency/          the per-vertex consistency maps
      texture/model.ply     the textured model of the corrected images
      report/index.html     the HTML report

:class:`SurveyLayout` and :class:`RunLayout` give the paths; this module imports nothing of
seacolour, so that any module can use it (the report reads a run folder without importing
the pipeline that writes it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

__all__ = ["COMPARE_DIR", "CONSISTENCY_DIR", "CORRECT_JOURNAL", "IMAGES_DIR", "LOCK_NAME",
           "MESH_NAME", "MESH_NAMES", "METRICS_NAME", "MODEL_NAME", "PLOTS_DIR", "RANGES_DIR",
           "RANGES_JOURNAL", "RANGES_JSON", "REPORT_DIR", "REPORT_NAME", "RUN_INPUTS",
           "RUN_JOURNAL", "SFM_DIR", "SFM_JSON", "TEXTURE_DIR", "TEXTURE_NAME", "WORK_DIR",
           "RunLayout", "SurveyLayout", "correct_journal"]

# -- the survey folder ----------------------------------------------------------------------
IMAGES_DIR = "images"
RANGES_DIR = "ranges"
SFM_DIR = "sfm"
#: The surface model's names, in the order discovery prefers them.
MESH_NAMES = ("mesh.ply", "mesh.obj")
#: The mesh seacolour writes (``seacolour sfm``, the simulator).
MESH_NAME = MESH_NAMES[0]
#: ``SURVEY/seacolour``: the stages' default outputs.
WORK_DIR = "seacolour"
#: ``SURVEY/sfm/seacolour.json``: the SfM model's units and source (``seacolour sfm``,
#: the simulator).
SFM_JSON = "seacolour.json"
#: ``SURVEY/seacolour/ranges.json``: how ``seacolour ranges`` made the range maps (units,
#: residuals at the SfM points, suspect maps); the fit reads it.
RANGES_JSON = "ranges.json"
#: ``SURVEY/seacolour/ranges-job.json``: the ``ranges`` job's journal.
RANGES_JOURNAL = "ranges-job.json"

# -- the run folder -------------------------------------------------------------------------
#: The model file (``fit``'s default name, in the survey's work folder or a run folder).
MODEL_NAME = "model.npz"
METRICS_NAME = "metrics.json"
COMPARE_DIR = "compare"
PLOTS_DIR = "plots"
CONSISTENCY_DIR = "consistency"
TEXTURE_DIR = "texture"
TEXTURE_NAME = "model.ply"
REPORT_DIR = "report"
REPORT_NAME = "index.html"
#: The run folder's journal: the job's arguments and the stages it finished, so that
#: rerunning the same job continues it (:func:`seacolour.pipeline.run_survey`).
RUN_JOURNAL = ".seacolour-run.json"
#: ``correct``'s job journal, in its output folder (:mod:`seacolour.journal`).
CORRECT_JOURNAL = ".seacolour-correct.json"
#: An output folder's lock file (:func:`seacolour.guard.output_lock`).
LOCK_NAME = ".seacolour.lock"
#: What a run folder holds that its report reads: never written over by the report.
RUN_INPUTS = (IMAGES_DIR, COMPARE_DIR, MODEL_NAME, METRICS_NAME, PLOTS_DIR, CONSISTENCY_DIR,
              TEXTURE_DIR)


@dataclass(frozen=True)
class SurveyLayout:
    """The paths of a survey folder, whether or not they exist.

    Examples
    --------
    >>> layout = SurveyLayout.of("dive")
    >>> layout.ranges.as_posix(), layout.mesh.as_posix(), layout.work.as_posix()
    ('dive/ranges', 'dive/mesh.ply', 'dive/seacolour')
    """

    root: Path

    @classmethod
    def of(cls, root: str | os.PathLike) -> SurveyLayout:
        """The layout of the survey folder ``root``."""
        return cls(Path(root))

    @property
    def images(self) -> Path:
        """``SURVEY/images``."""
        return self.root / IMAGES_DIR

    @property
    def ranges(self) -> Path:
        """``SURVEY/ranges``."""
        return self.root / RANGES_DIR

    @property
    def sfm(self) -> Path:
        """``SURVEY/sfm``."""
        return self.root / SFM_DIR

    @property
    def mesh(self) -> Path:
        """``SURVEY/mesh.ply``: where seacolour writes the mesh."""
        return self.root / MESH_NAME

    @property
    def meshes(self) -> list[Path]:
        """Every name the mesh may have (:data:`MESH_NAMES`), preferred first."""
        return [self.root / name for name in MESH_NAMES]

    @property
    def work(self) -> Path:
        """``SURVEY/seacolour``: where stages put their default outputs."""
        return self.root / WORK_DIR


@dataclass(frozen=True)
class RunLayout:
    """The paths of a run folder (what ``seacolour run`` writes), whether or not they exist.

    Examples
    --------
    >>> run = RunLayout.of("out")
    >>> run.model.as_posix(), run.compared("pixel").as_posix(), run.texture.as_posix()
    ('out/model.npz', 'out/compare/pixel', 'out/texture/model.ply')
    """

    root: Path

    @classmethod
    def of(cls, root: str | os.PathLike) -> RunLayout:
        """The layout of the run folder ``root``."""
        return cls(Path(root))

    @property
    def journal(self) -> Path:
        """``OUT/.seacolour-run.json``."""
        return self.root / RUN_JOURNAL

    @property
    def model(self) -> Path:
        """``OUT/model.npz``."""
        return self.root / MODEL_NAME

    @property
    def images(self) -> Path:
        """``OUT/images``: the run's own corrected images."""
        return self.root / IMAGES_DIR

    @property
    def compare(self) -> Path:
        """``OUT/compare``: the folders of the other modes' corrected images."""
        return self.root / COMPARE_DIR

    def compared(self, mode: str) -> Path:
        """``OUT/compare/<mode>``: mode ``mode``'s corrected images (``--compare``)."""
        return self.compare / mode

    @property
    def metrics(self) -> Path:
        """``OUT/metrics.json``."""
        return self.root / METRICS_NAME

    @property
    def plots(self) -> Path:
        """``OUT/plots``."""
        return self.root / PLOTS_DIR

    @property
    def consistency(self) -> Path:
        """``OUT/consistency``."""
        return self.root / CONSISTENCY_DIR

    @property
    def texture_dir(self) -> Path:
        """``OUT/texture``."""
        return self.root / TEXTURE_DIR

    @property
    def texture(self) -> Path:
        """``OUT/texture/model.ply``: the textured model of the corrected images."""
        return self.texture_dir / TEXTURE_NAME

    @property
    def report_dir(self) -> Path:
        """``OUT/report``."""
        return self.root / REPORT_DIR

    @property
    def report(self) -> Path:
        """``OUT/report/index.html``."""
        return self.report_dir / REPORT_NAME

    @property
    def inputs(self) -> list[Path]:
        """What the run's report reads (:data:`RUN_INPUTS`), never written over by it."""
        return [self.root / name for name in RUN_INPUTS]


def correct_journal(folder: str | os.PathLike) -> Path:
    """``correct``'s job journal in its output folder ``folder``."""
    return Path(folder) / CORRECT_JOURNAL
