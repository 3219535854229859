# town2: an irregular town of ~320 m x 290 m with a five-way knot of roads. The central node v
# joins four roads at uneven angles; corners p, y, r, x are rounded; three roads are curved.
# The recording route is a figure eight through v: 6 left and 2 right turns, ~1.1 km.
# Denser, taller buildings with the other four facade styles; wider sidewalks; more conifers.
name: town2
seed: 2
lane_width: 3.5
curb_width: 0.3
curb_height: 0.15
sidewalk_width: 4.0
corner_radius: 16.0
intersection_size: 12.0
ground_resolution: 0.1
margin: 30.0
dash_length: 4.0
dash_gap: 8.0
nodes:
  p: [0.0, 0.0]
  q: [130.0, -15.0]
  y: [210.0, -40.0]
  r: [280.0, 10.0]
  s: [300.0, 150.0]
  x: [220.0, 250.0]
  t: [110.0, 220.0]
  u: [-10.0, 150.0]
  v: [140.0, 95.0]
roads:
  - {id: south_curve, from: p, to: q, bulge: -8.0}
  - {id: south_road, from: q, to: y}
  - {id: east_link, from: y, to: r}
  - {id: east_curve, from: r, to: s, bulge: -15.0}
  - {id: north_east, from: s, to: x}
  - {id: north_curve, from: x, to: t, bulge: 12.0}
  - {id: north_west, from: t, to: u}
  - {id: west_curve, from: u, to: p, bulge: 10.0}
  - {id: spine_south, from: q, to: v}
  - {id: spine_north, from: v, to: t}
  - {id: diagonal_east, from: v, to: s}
  - {id: diagonal_west, from: v, to: u}
route: [q, v, s, x, t, v, u, p, q]
buildings:
  styles: [4, 5, 6, 7]
  frontage: [8.0, 16.0]
  depth: [8.0, 14.0]
  height: [10.0, 32.0]
  gap: [0.8, 3.0]
  setback: [1.0, 2.5]
  probability: 0.95
trees:
  spacing: 10.0
  jitter: 1.5
  probability: 0.7
  park_count: 90
  conifer_share: 0.55
poles:
  spacing: 28.0
  height: 7.0
signs:
  enabled: true
  styles: [1, 2, 3, 4]
  probability: 1.0
