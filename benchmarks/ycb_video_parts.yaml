# The parts file of the tutorial in docs/twin.md and of benchmarks/bench_twin_real.py: the 16
# YCB-Video objects of ../shared/data/real/ycb_video/ as their scanned meshes (metres). Copy it next
# to the meshes (every file a parts file names stays inside its folder):
#   mkdir -p cell && cp -r ../shared/data/real/ycb_video/models cell/models
#   cp benchmarks/ycb_video_parts.yaml cell/parts.yaml
# The shared meshes ship without their texture maps, so each part gets a plain colour near its real
# packaging's (chosen by eye from product photographs, never from the labelled frames); boxes, cans
# and bottles stand as often as they lie.
per_scene: [4, 7]
parts:
  - {name: 002_master_chef_can, mesh: models/002_master_chef_can/textured_simple.obj, unit: m,
     material: {color: [0.15, 0.32, 0.62]}, rest: mixed, upright_fraction: 0.5}
  - {name: 003_cracker_box, mesh: models/003_cracker_box/textured_simple.obj, unit: m,
     material: {color: [0.75, 0.12, 0.10]}, rest: mixed, upright_fraction: 0.5}
  - {name: 004_sugar_box, mesh: models/004_sugar_box/textured_simple.obj, unit: m,
     material: {color: [0.90, 0.85, 0.45]}, rest: mixed, upright_fraction: 0.5}
  - {name: 005_tomato_soup_can, mesh: models/005_tomato_soup_can/textured_simple.obj, unit: m,
     material: {color: [0.72, 0.14, 0.12]}, rest: mixed, upright_fraction: 0.5}
  - {name: 006_mustard_bottle, mesh: models/006_mustard_bottle/textured_simple.obj, unit: m,
     material: {color: [0.95, 0.80, 0.10]}, rest: mixed, upright_fraction: 0.5}
  - {name: 007_tuna_fish_can, mesh: models/007_tuna_fish_can/textured_simple.obj, unit: m,
     material: {color: [0.30, 0.40, 0.60]}, rest: mixed, upright_fraction: 0.5}
  - {name: 008_pudding_box, mesh: models/008_pudding_box/textured_simple.obj, unit: m,
     material: {color: [0.55, 0.22, 0.15]}, rest: mixed, upright_fraction: 0.5}
  - {name: 009_gelatin_box, mesh: models/009_gelatin_box/textured_simple.obj, unit: m,
     material: {color: [0.80, 0.15, 0.20]}, rest: mixed, upright_fraction: 0.5}
  - {name: 010_potted_meat_can, mesh: models/010_potted_meat_can/textured_simple.obj, unit: m,
     material: {color: [0.20, 0.30, 0.60]}, rest: mixed, upright_fraction: 0.5}
  - {name: 011_banana, mesh: models/011_banana/textured_simple.obj, unit: m,
     material: {color: [0.95, 0.85, 0.25]}, rest: stable}
  - {name: 024_bowl, mesh: models/024_bowl/textured_simple.obj, unit: m,
     material: {color: [0.75, 0.10, 0.10]}, rest: stable}
  - {name: 025_mug, mesh: models/025_mug/textured_simple.obj, unit: m,
     material: {color: [0.70, 0.10, 0.10]}, rest: stable}
  - {name: 035_power_drill, mesh: models/035_power_drill/textured_simple.obj, unit: m,
     material: {color: [0.10, 0.50, 0.50]}, rest: stable}
  - {name: 036_wood_block, mesh: models/036_wood_block/textured_simple.obj, unit: m,
     material: {color: [0.75, 0.60, 0.40]}, rest: mixed, upright_fraction: 0.5}
  - {name: 040_large_marker, mesh: models/040_large_marker/textured_simple.obj, unit: m,
     material: {color: [0.15, 0.15, 0.15]}, rest: stable}
  - {name: 061_foam_brick, mesh: models/061_foam_brick/textured_simple.obj, unit: m,
     material: {color: [0.80, 0.20, 0.15]}, rest: mixed, upright_fraction: 0.5}
