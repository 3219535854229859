# town1: a 3 x 3 block grid (300 m x 200 m) with one curved avenue (f-c) and one curved
# street (a-b). Corners a, c, g, i are rounded; b, d, f, h are T junctions, e a crossroads.
# The recording route is a figure eight through e: 6 left and 2 right turns, ~1 km.
name: town1
seed: 1
lane_width: 3.5
curb_width: 0.3
curb_height: 0.15
sidewalk_width: 3.0
corner_radius: 14.0
intersection_size: 10.0
ground_resolution: 0.1
margin: 30.0
nodes:
  a: [0.0, 200.0]
  b: [150.0, 200.0]
  c: [300.0, 200.0]
  d: [0.0, 100.0]
  e: [150.0, 100.0]
  f: [300.0, 100.0]
  g: [0.0, 0.0]
  h: [150.0, 0.0]
  i: [300.0, 0.0]
roads:
  - {id: north_west, from: a, to: b, bulge: 8.0}
  - {id: north_east, from: b, to: c}
  - {id: west_upper, from: a, to: d}
  - {id: centre_upper, from: b, to: e}
  - {id: avenue, from: f, to: c, bulge: -20.0}
  - {id: mid_west, from: d, to: e}
  - {id: mid_east, from: e, to: f}
  - {id: west_lower, from: d, to: g}
  - {id: centre_lower, from: e, to: h}
  - {id: east_lower, from: f, to: i}
  - {id: south_west, from: g, to: h}
  - {id: south_east, from: h, to: i}
route: [g, h, e, f, c, b, e, d, g]
buildings:
  styles: [0, 1, 2, 3]
  frontage: [10.0, 22.0]
  depth: [10.0, 16.0]
  height: [8.0, 22.0]
  gap: [2.0, 6.0]
  setback: [1.5, 4.0]
  probability: 0.85
trees:
  spacing: 14.0
  jitter: 2.0
  probability: 0.8
  park_count: 40
  conifer_share: 0.2
poles:
  spacing: 35.0
  height: 6.5
signs:
  enabled: true
  styles: [1, 2, 3, 4]
