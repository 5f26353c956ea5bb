"""Importers for the released datasets: E-Grasp and Neuro-Grasp frames and grasp labels.

Both turn a release folder into a frames file (docs/formats.md); see docs/datasets.md for the
layouts they expect.
"""

from evgrasp.importers.common import ImportOptions
from evgrasp.importers.egrasp import EGRASP_WINDOW_US, import_egrasp, scan_egrasp
from evgrasp.importers.neurograsp import import_neurograsp, scan_neurograsp
from evgrasp.importers.rects import GraspFile, box_to_rect, parse_grasp_file

__all__ = ["EGRASP_WINDOW_US", "GraspFile", "ImportOptions", "box_to_rect", "import_egrasp",
           "import_neurograsp", "parse_grasp_file", "scan_egrasp", "scan_neurograsp"]
