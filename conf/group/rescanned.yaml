# Two mustard bottles as separate scans would give them: the second mesh's frame is turned 35
# degrees about its vertical axis and shifted (examples/make_mesh_group.py wrote the files), so
# the two meshes do not share a frame and the ranking has to find each match by its search.
name: rescanned
source: files
allow_external_textures: false
objects:
  - name: mustard_classic
    mesh: ${root}/examples/rescanned/mustard_classic/mesh.obj
    units: mm
    diff_mask: ${root}/examples/rescanned/mustard_classic/diff_mask.png
  - name: mustard_hot
    mesh: ${root}/examples/rescanned/mustard_hot/mesh.obj
    units: mm
    diff_mask: ${root}/examples/rescanned/mustard_hot/diff_mask.png
