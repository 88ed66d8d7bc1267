# DexKnot bag catalog: the bag instances of the simulated world.
# Add a bag by adding an entry under `bags:` and naming it in a set; no code changes.
#
# sets:                   which bags each use draws from
#   correspondence        manual-deformation videos (encoder training); these videos carry keypoint markers
#   demonstration         scripted demonstrations (no markers): 2 correspondence types + 1 new type, all with
#                         long handles (>= 0.38 m): threading one handle through the other's eye needs the
#                         length (shorter handles stretch > 25 % in the expert's threading move)
#   evaluation            novel bags for closed-loop evaluation (never seen in training)
# bags.<id>:
#   body.shape            box | ellipsoid: the rigid bag body resting on the table
#   body.width            m, left-right extent (bag y axis; the two handles sit along it), > 0
#   body.height           m, table to rim, > 0
#   body.depth            m, front-back extent (bag x axis), > 0
#   body.mass             kg, > 0
#   handle.length         m, arc length of one handle between its two rim pins; > 1.2 x rim_gap
#   handle.rim_gap        m, distance between a handle's two pins on the rim, > 0
#   handle.edge_inset     m, distance of the outer pin from the body's side edge, >= 0;
#                         edge_inset + rim_gap < width / 2 (the handles must not overlap)
#   handle.ribbon_width   m, full width of the handle when splayed flat (TF, IF: box section)
#   handle.ribbon_thickness  m, full thickness of the splayed ribbon, < ribbon_width
#   handle.rope_radius    m, radius of the handle when compressed into a rope (VC, HC, DC)
#   handle.young          Pa, Young's modulus of the handle rod (bending/twist stiffness), > 0
#   handle.damping        N s/m, edge damping of the handle, >= 0
#   handle.mass           kg, mass of one handle, > 0
#   colour.body/body2     RGB 0..1: the two colours of the body texture
#   colour.handle/handle2 RGB 0..1: handle colour and the colour of its printed bands (texture)
#   colour.marker         RGB 0..1: keypoint markers (drawn in correspondence videos only)
#   texture.kind          checker | gradient | flat (MuJoCo builtin cube texture of the body)
#   texture.scale         integer 1..64, pattern repeats across the body
#   texture.marks         0..0.5, fraction of random print dots on the body texture (tracking features)
#   deformations          optional list of the states this bag may be shown in (VC HC DC TF IF); default all

sets:
  correspondence: [bag01, bag02, bag03, bag04, bag05, bag06]
  demonstration: [bag04, bag06, bag07]
  evaluation: [bag08, bag09, bag10]

bags:
  bag01:   # white supermarket bag, medium
    body: {shape: box, width: 0.30, height: 0.26, depth: 0.12, mass: 0.30}
    handle: {length: 0.34, rim_gap: 0.09, edge_inset: 0.025, ribbon_width: 0.030, ribbon_thickness: 0.0015,
             rope_radius: 0.0045, young: 2.0e6, damping: 0.002, mass: 0.015}
    colour: {body: [0.92, 0.92, 0.90], body2: [0.80, 0.82, 0.85], handle: [0.95, 0.95, 0.93],
             handle2: [0.35, 0.45, 0.85], marker: [1.0, 0.1, 0.1]}
    texture: {kind: checker, scale: 6, marks: 0.03}
  bag02:   # red shopping bag, wide and low
    body: {shape: box, width: 0.38, height: 0.22, depth: 0.14, mass: 0.35}
    handle: {length: 0.40, rim_gap: 0.12, edge_inset: 0.03, ribbon_width: 0.036, ribbon_thickness: 0.0015,
             rope_radius: 0.005, young: 3.0e6, damping: 0.002, mass: 0.02}
    colour: {body: [0.80, 0.12, 0.12], body2: [0.95, 0.85, 0.20], handle: [0.85, 0.15, 0.15],
             handle2: [0.98, 0.95, 0.90], marker: [0.1, 0.9, 0.2]}
    texture: {kind: checker, scale: 4, marks: 0.04}
  bag03:   # blue bag, tall and narrow
    body: {shape: box, width: 0.24, height: 0.32, depth: 0.10, mass: 0.25}
    handle: {length: 0.30, rim_gap: 0.08, edge_inset: 0.02, ribbon_width: 0.026, ribbon_thickness: 0.0012,
             rope_radius: 0.004, young: 1.5e6, damping: 0.002, mass: 0.012}
    colour: {body: [0.15, 0.30, 0.75], body2: [0.85, 0.88, 0.95], handle: [0.20, 0.35, 0.80],
             handle2: [0.95, 0.95, 0.30], marker: [1.0, 0.5, 0.0]}
    texture: {kind: gradient, scale: 8, marks: 0.05}
  bag04:   # yellow bag, rounded body, long handles
    body: {shape: ellipsoid, width: 0.32, height: 0.24, depth: 0.14, mass: 0.30}
    handle: {length: 0.44, rim_gap: 0.10, edge_inset: 0.03, ribbon_width: 0.032, ribbon_thickness: 0.0015,
             rope_radius: 0.005, young: 2.5e6, damping: 0.002, mass: 0.018}
    colour: {body: [0.95, 0.80, 0.15], body2: [0.30, 0.25, 0.20], handle: [0.95, 0.82, 0.20],
             handle2: [0.20, 0.20, 0.20], marker: [0.8, 0.0, 0.8]}
    texture: {kind: checker, scale: 10, marks: 0.02}
  bag05:   # green bag, small, short stiff handles
    body: {shape: box, width: 0.26, height: 0.20, depth: 0.10, mass: 0.20}
    handle: {length: 0.28, rim_gap: 0.085, edge_inset: 0.02, ribbon_width: 0.024, ribbon_thickness: 0.0015,
             rope_radius: 0.0045, young: 5.0e6, damping: 0.002, mass: 0.012}
    colour: {body: [0.20, 0.65, 0.30], body2: [0.95, 0.95, 0.95], handle: [0.25, 0.70, 0.35],
             handle2: [0.98, 0.98, 0.98], marker: [1.0, 0.1, 0.4]}
    texture: {kind: checker, scale: 5, marks: 0.03}
  bag06:   # black bag, large, wide ribbons
    body: {shape: box, width: 0.40, height: 0.30, depth: 0.16, mass: 0.40}
    handle: {length: 0.42, rim_gap: 0.13, edge_inset: 0.035, ribbon_width: 0.040, ribbon_thickness: 0.0018,
             rope_radius: 0.0055, young: 2.0e6, damping: 0.002, mass: 0.022}
    colour: {body: [0.12, 0.12, 0.14], body2: [0.45, 0.45, 0.50], handle: [0.15, 0.15, 0.17],
             handle2: [0.85, 0.85, 0.85], marker: [0.1, 1.0, 1.0]}
    texture: {kind: checker, scale: 7, marks: 0.04}
  bag07:   # demonstration-only type: orange, rounded, medium
    body: {shape: ellipsoid, width: 0.34, height: 0.26, depth: 0.13, mass: 0.32}
    handle: {length: 0.38, rim_gap: 0.11, edge_inset: 0.03, ribbon_width: 0.034, ribbon_thickness: 0.0015,
             rope_radius: 0.005, young: 2.5e6, damping: 0.002, mass: 0.018}
    colour: {body: [0.95, 0.50, 0.10], body2: [0.98, 0.90, 0.75], handle: [0.95, 0.55, 0.15],
             handle2: [0.40, 0.20, 0.05], marker: [0.1, 0.3, 1.0]}
    texture: {kind: gradient, scale: 6, marks: 0.03}
  bag08:   # novel: purple, very wide, long soft handles
    body: {shape: box, width: 0.44, height: 0.24, depth: 0.15, mass: 0.40}
    handle: {length: 0.48, rim_gap: 0.14, edge_inset: 0.04, ribbon_width: 0.042, ribbon_thickness: 0.0015,
             rope_radius: 0.0055, young: 1.2e6, damping: 0.002, mass: 0.024}
    colour: {body: [0.50, 0.20, 0.65], body2: [0.90, 0.85, 0.95], handle: [0.55, 0.25, 0.70],
             handle2: [0.95, 0.95, 0.60], marker: [1.0, 0.9, 0.0]}
    texture: {kind: checker, scale: 9, marks: 0.03}
  bag09:   # novel: brown paper-like, tall, short handles
    body: {shape: box, width: 0.28, height: 0.34, depth: 0.14, mass: 0.35}
    handle: {length: 0.27, rim_gap: 0.09, edge_inset: 0.025, ribbon_width: 0.022, ribbon_thickness: 0.0015,
             rope_radius: 0.004, young: 4.0e6, damping: 0.002, mass: 0.012}
    colour: {body: [0.60, 0.45, 0.30], body2: [0.45, 0.32, 0.20], handle: [0.55, 0.40, 0.28],
             handle2: [0.95, 0.92, 0.85], marker: [0.0, 0.8, 0.3]}
    texture: {kind: flat, scale: 1, marks: 0.06}
  bag10:   # novel: light green, round and small, thin handles
    body: {shape: ellipsoid, width: 0.24, height: 0.20, depth: 0.12, mass: 0.20}
    handle: {length: 0.32, rim_gap: 0.07, edge_inset: 0.02, ribbon_width: 0.022, ribbon_thickness: 0.0012,
             rope_radius: 0.0035, young: 1.5e6, damping: 0.002, mass: 0.010}
    colour: {body: [0.65, 0.90, 0.60], body2: [0.30, 0.50, 0.30], handle: [0.60, 0.88, 0.55],
             handle2: [0.15, 0.30, 0.15], marker: [1.0, 0.2, 0.6]}
    texture: {kind: checker, scale: 5, marks: 0.04}
