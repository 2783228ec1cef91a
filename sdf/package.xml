<?xml version="1.0"?>
<!-- Makes the models in this folder loadable as package://endo_drake/... (Drake PackageMap). -->
<package format="2">
  <name>endo_drake</name>
  <version>0.1.0</version>
  <description>SDFormat models of endo-drake: Virtuose 6D arm, endoscope, instruments, LASTT trainer.</description>
  <maintainer email="endo-drake@localhost">endo-drake developers</maintainer>
  <license>BSD-3-Clause</license>
</package>
