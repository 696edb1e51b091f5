# The 21 YCB-Video objects (BOP ids 1..21). Lengths in millimetres, as in BOP's models_info.json.
# symmetric: the PoseCNN set used by the YCB-Video metrics (ADD-S for these objects).
# proxy: how the data generator approximates the object when no mesh is given: a shape with
# the object's real box size and a class colour; the texture pattern is derived from the id.
# A BOP models_info.json / models/*.ply given to the catalogue overrides sizes and shapes.
gripper_id: 22
objects:
  - {id: 1, name: 002_master_chef_can, diameter: 172.063, size: [102.289, 102.446, 140.144], symmetric: false,
     proxy: {shape: cylinder, color: [30, 80, 160]}}
  - {id: 2, name: 003_cracker_box, diameter: 269.573, size: [71.730, 163.977, 213.486], symmetric: false,
     proxy: {shape: box, color: [200, 30, 30]}}
  - {id: 3, name: 004_sugar_box, diameter: 198.377, size: [49.544, 94.048, 176.015], symmetric: false,
     proxy: {shape: box, color: [240, 230, 90]}}
  - {id: 4, name: 005_tomato_soup_can, diameter: 120.543, size: [67.854, 67.750, 102.037], symmetric: false,
     proxy: {shape: cylinder, color: [190, 60, 40]}}
  - {id: 5, name: 006_mustard_bottle, diameter: 196.463, size: [97.150, 66.620, 191.408], symmetric: false,
     proxy: {shape: box, color: [250, 200, 0]}}
  - {id: 6, name: 007_tuna_fish_can, diameter: 89.797, size: [85.510, 85.614, 33.511], symmetric: false,
     proxy: {shape: cylinder, color: [70, 110, 200]}}
  - {id: 7, name: 008_pudding_box, diameter: 142.543, size: [137.848, 128.791, 38.828], symmetric: false,
     proxy: {shape: box, color: [140, 90, 50]}}
  - {id: 8, name: 009_gelatin_box, diameter: 114.053, size: [89.355, 101.109, 30.120], symmetric: false,
     proxy: {shape: box, color: [230, 120, 160]}}
  - {id: 9, name: 010_potted_meat_can, diameter: 129.540, size: [102.123, 60.322, 83.637], symmetric: false,
     proxy: {shape: box, color: [60, 60, 140]}}
  - {id: 10, name: 011_banana, diameter: 197.796, size: [108.888, 178.412, 36.670], symmetric: false,
     proxy: {shape: box, color: [250, 240, 120]}}
  - {id: 11, name: 019_pitcher_base, diameter: 259.534, size: [148.997, 144.769, 242.640], symmetric: false,
     proxy: {shape: box, color: [40, 120, 230]}}
  - {id: 12, name: 021_bleach_cleanser, diameter: 259.566, size: [102.406, 67.712, 250.640], symmetric: false,
     proxy: {shape: box, color: [245, 245, 245]}}
  - {id: 13, name: 024_bowl, diameter: 161.922, size: [161.444, 161.113, 54.970], symmetric: true,
     proxy: {shape: cylinder, color: [200, 40, 60]}}
  - {id: 14, name: 025_mug, diameter: 124.990, size: [116.966, 93.075, 81.384], symmetric: false,
     proxy: {shape: box, color: [170, 30, 30]}}
  - {id: 15, name: 035_power_drill, diameter: 226.170, size: [184.241, 187.434, 57.317], symmetric: false,
     proxy: {shape: box, color: [20, 140, 120]}}
  - {id: 16, name: 036_wood_block, diameter: 237.299, size: [103.951, 103.548, 205.890], symmetric: true,
     proxy: {shape: box, color: [180, 140, 90]}}
  - {id: 17, name: 037_scissors, diameter: 203.973, size: [96.080, 201.544, 15.716], symmetric: false,
     proxy: {shape: box, color: [90, 50, 130]}}
  - {id: 18, name: 040_large_marker, diameter: 121.365, size: [21.039, 120.845, 18.877], symmetric: false,
     proxy: {shape: box, color: [30, 30, 30]}}
  - {id: 19, name: 051_large_clamp, diameter: 174.746, size: [119.956, 171.278, 39.150], symmetric: true,
     proxy: {shape: box, color: [255, 140, 0]}}
  - {id: 20, name: 052_extra_large_clamp, diameter: 217.094, size: [209.794, 164.360, 36.333], symmetric: true,
     proxy: {shape: box, color: [120, 200, 40]}}
  - {id: 21, name: 061_foam_brick, diameter: 102.903, size: [52.630, 77.842, 51.131], symmetric: true,
     proxy: {shape: box, color: [220, 60, 120]}}
