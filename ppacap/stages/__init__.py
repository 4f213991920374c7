"""The registry of stages that ``ppacap run`` pipelines and the stage commands can name."""

from ppacap.pipeline.stage import Stage
from ppacap.stages.drone_path import DRONE_PATH
from ppacap.stages.perception import DETECT, HEADING, LOCALIZE, TRACK
from ppacap.stages.plan import PLAN
from ppacap.stages.reconstruct import RECONSTRUCT
from ppacap.stages.trim import TRIM

STAGES: dict[str, Stage] = {stage.name: stage for stage in (TRIM, DRONE_PATH, DETECT, LOCALIZE, HEADING, TRACK, PLAN, RECONSTRUCT)}

__all__ = ["STAGES"]
