# The default twin's parts: the nine parts of the paper's NIST-style task board, with the paper's
# dimensions (inches). `rgbdman synth --parts FILE` takes a file of this form (docs/twin.md);
# a user's parts usually name mesh files (mesh: part.stl) instead of procedural shapes.
per_scene: [6, 9]   # parts a scene, dealt from shuffled rounds of the nine classes (balanced counts)
parts:
  - name: large_gear
    shape: {gear: {outer_diameter: 2.42, height: 0.69, teeth: 24, bore_fraction: 0.35}}
    unit: inch
    material: brass
    rest: upright
  - name: small_gear
    shape: {gear: {outer_diameter: 1.64, height: 0.66, teeth: 16, bore_fraction: 0.35}}
    unit: inch
    material: brass
    rest: upright
  - name: usb_c_connector
    shape: {box: [0.25, 0.47, 1.45]}
    unit: inch
    material: grey_plastic
    rest: stable
    poses_deg: [[0, 90, 0], [90, 0, 0]]   # on its wide face or on its edge
  - name: hex_nut
    shape: {hex_nut: {across_flats: 0.93, hole_diameter: 0.54, height: 0.43}}
    unit: inch
    material: steel
    rest: upright
  - name: waterproof_connector
    shape: {capped_box: [1.27, 2.51, 0.99]}
    unit: inch
    material: black_plastic
    rest: stable
    poses_deg: [[0, 0, 0], [90, 0, 0]]    # cap up, or on its side
  - name: large_rect_pin
    shape: {box: [0.39, 0.62, 1.19]}
    unit: inch
    material: steel
    rest: in_hole                         # upright in a free hole of the board (55 %), else lying
    hole_fraction: 0.55
    sink_fraction: 0.35
    poses_deg: [[90, 0, 0]]
  - name: small_rect_pin
    shape: {box: [0.31, 0.47, 1.14]}
    unit: inch
    material: steel
    rest: in_hole
    poses_deg: [[90, 0, 0]]
  - name: large_round_pin
    shape: {cylinder: [0.62, 1.19]}
    unit: inch
    material: steel
    rest: in_hole
    poses_deg: [[90, 0, 0]]
  - name: small_round_pin
    shape: {cylinder: [0.47, 1.17]}
    unit: inch
    material: steel
    rest: in_hole
    poses_deg: [[90, 0, 0]]
