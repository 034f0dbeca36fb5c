"""The file-level stages of the pipeline, one module each (hloc style).

:mod:`seacolour.stages.fit` (``fit_survey``), :mod:`seacolour.stages.correct`
(``correct_survey``) and :mod:`seacolour.stages.run` (``run_survey``: a main of named steps
that return paths), on :mod:`seacolour.stages.statistics` (the statistics pass),
:mod:`seacolour.stages.select` (``--mode auto``) and :mod:`seacolour.stages.common` (reading
a survey's images the same way in every stage). :mod:`seacolour.pipeline` re-exports their
public names. Every file name they write is :mod:`seacolour.layout`'s.

Each stage takes paths and returns the paths or objects the next stage takes, so the same
pipeline runs from Python and from the CLI (a thin layer over these modules). The array work
is in :mod:`seacolour.stats`, :mod:`seacolour.fit` and :mod:`seacolour.correct`; these modules
only read, schedule and write.

Parallelism: every per-image loop runs on a :class:`~seacolour.scheduler.Scheduler` (a
local thread pool by default, or Dask's schedulers and clusters). The statistics pass cuts
the images into fixed jobs, each with its own :class:`~seacolour.stats.SurveyStats`, merged
by a fixed tree; the per-pixel fit runs in bands of rows; ``correct`` is one job per image.
Results are bit for bit the same on every scheduler.

Faults: an image (or range map) that cannot be decoded is skipped with a warning naming it
and listed in the model (``survey.skipped``) or in the correction's job journal, unless
``strict``. ``correct`` resumes an interrupted run of the same job (:mod:`seacolour.journal`);
``run`` checks every input before it writes and resumes stage by stage (its own journal,
:data:`~seacolour.layout.RUN_JOURNAL`, and ``correct``'s for the images).
"""
