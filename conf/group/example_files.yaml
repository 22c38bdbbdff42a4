# A group made of mesh files, as a user's own objects would be: see "Your own objects" in the
# README. Paths may be absolute or relative to the folder make is run from; ${root} is the project.
name: example_files
source: files
allow_external_textures: false   # refuse textures outside each mesh's own folder
objects:
  - name: juice_lemon
    mesh: ${root}/examples/mesh_group/juice_lemon/mesh.obj
    units: mm                     # m, cm, mm or auto
    diff_mask: ${root}/examples/mesh_group/juice_lemon/diff_mask.png   # optional
  - name: juice_strawberry
    mesh: ${root}/examples/mesh_group/juice_strawberry/mesh.obj
    units: mm
    diff_mask: ${root}/examples/mesh_group/juice_strawberry/diff_mask.png
