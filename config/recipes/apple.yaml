# Apples: rounder and larger than potatoes, slower belt; bruises (dark spots) are milled,
# greening is not a defect for apples.
name: apple
product: apple

belt:
  speed_mm_s: 300
  ramp_mm_s2: 400

product_size:
  length_mm: [65, 90]
  width_mm: [65, 90]
  height_mm: [60, 85]
  min_length_mm: 30
  min_gap_mm: 5
  min_spacing_mm: 40

cameras:
  frame_interval_s: 0.020408163
  trigger_offset_mm: 0.0
  idle_laser: false
  idle_led: false
  trigger_pulse_cycles: 1

vision:
  classifier: knn
  model_file: config/models/apple_knn.skops
  model_sha256: b3bea4576a4b5cdb6875a506c4ae91e68d191c9e9f176543e2d03a877948f874
  min_defect_diameter_mm: 3.0
  max_object_height_mm: 90.0
  timeout_s: 0.6

defects:
  dark_spot: {treatment: mill}
  greening: {treatment: ignore}
  dent: {treatment: mill}
  bump: {treatment: ignore}

treatment:
  l_offset_mm: 12.0
  tolerance_mm: 1.0
  water_jet: {feed_mm_s: 120.0, coverage_margin_mm: 1.0, pitch_mm: 2.0}
  mill: {depth_mm: 2.0, feed_mm_s: 50.0, dwell_s: 0.03}

planning:
  voxel_mm: 4.0
  method: complete
  timeout_s: 0.1

scheduling:
  policy: edf
  margin_s: 0.05
  window_entry_margin_mm: 0.0
  window_exit_margin_mm: 20.0

sorting:
  divert: [uninspected, missed]   # what leaves the line is treated or diverted
