"""Project layout: the sdf/ package that Drake resolves as package://endo_drake/."""

from pydrake.multibody.parsing import PackageMap

from endo_drake.paths import SDF_DIR, register_package


def test_sdf_folder_is_the_endo_drake_package():
    package_map = PackageMap.MakeEmpty()
    register_package(package_map)
    register_package(package_map)  # idempotent
    assert package_map.Contains("endo_drake")
    assert package_map.GetPath("endo_drake").rstrip("/") == str(SDF_DIR)
