"""Where the repository's data folders are (a source checkout: `pip install -e .`)."""

from __future__ import annotations

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
#: SDFormat models, a ROS-style package named "endo_drake" (sdf/package.xml).
SDF_DIR = REPO_ROOT / "sdf"
#: Trained segmentation weights and their model cards.
MODELS_DIR = REPO_ROOT / "models"
#: The shared real endoscopic evaluation sets beside the checkout (may be absent).
REALDATA_DIR = REPO_ROOT.parent / "shared" / "realdata"
#: Committed figures (overlays of real frames, ...).
FIGURES_DIR = REPO_ROOT / "analysis" / "figures"

__all__ = ["FIGURES_DIR", "MODELS_DIR", "REALDATA_DIR", "REPO_ROOT", "SDF_DIR",
           "register_package"]


def register_package(package_map) -> None:
    """Add package://endo_drake/ (the sdf/ folder) to a pydrake PackageMap.

    Raises:
        FileNotFoundError: sdf/package.xml is missing (not a source checkout).
    """
    package_xml = SDF_DIR / "package.xml"
    if not package_xml.is_file():
        raise FileNotFoundError(f"{package_xml} is missing: endo_drake's models need a source "
                                "checkout installed with `pip install -e .`")
    if not package_map.Contains("endo_drake"):
        package_map.AddPackageXml(str(package_xml))
