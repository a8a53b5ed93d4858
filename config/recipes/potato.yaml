# Potatoes: dark spots and greening are cut out by the water jet, dents are milled,
# bumps are left. Belt at 0.5 m/s.
name: potato
product: potato

belt:
  speed_mm_s: 500
  ramp_mm_s2: 500
  min_speed_mm_s: 200     # `cellctl speed` (OPC UA MachSpeed) takes 200 up to speed_mm_s

product_size:
  length_mm: [55, 90]
  width_mm: [40, 60]
  height_mm: [35, 50]
  min_length_mm: 20       # light-barrier pulses shorter than this are chatter
  min_gap_mm: 5           # gaps shorter than this do not separate two objects
  min_spacing_mm: 30      # leading edges closer than this cannot both be imaged

cameras:
  frame_interval_s: 0.020408163   # 1/49 s: laser -> LED -> relief frame
  trigger_offset_mm: 0.0          # first exposure when the leading edge is at camera_x_mm + this
  idle_laser: false
  idle_led: false
  trigger_pulse_cycles: 1

vision:
  classifier: svm
  model_file: config/models/potato_svm.skops
  model_sha256: e08ffe847e13f6f4ae939aea859febb3c6b84f5a0019110968c8d44d5db91203
  min_defect_diameter_mm: 3.0
  max_object_height_mm: 60.0
  timeout_s: 0.6

defects:
  dark_spot: {treatment: water_jet}
  greening: {treatment: water_jet}
  dent: {treatment: mill}
  bump: {treatment: ignore}

treatment:
  l_offset_mm: 10.0       # > sqrt(3) x planning.voxel_mm
  tolerance_mm: 1.0
  water_jet:
    feed_mm_s: 300.0
    coverage_margin_mm: 1.0
    pitch_mm: 2.5
    # The spiral goes out further by what the vision's uncertainty of the goal's
    # centre exceeds tolerance_mm by, at most uncertainty_max_mm (docs/operations.md,
    # Recipes, "Treatments").
    cover_uncertainty: true
    uncertainty_max_mm: 4.0
  mill:
    depth_mm: 3.0
    feed_mm_s: 60.0
    dwell_s: 0.03
    # A dent whose centre the vision is unsure of by more than tolerance_mm is milled
    # as a pocket at the depth, out to that uncertainty less the tolerance
    # (docs/operations.md, Recipes, "Treatments").
    pocket: true
    pocket_pitch_mm: 2.0
    pocket_max_mm: 3.0

planning:
  voxel_mm: 4.0
  method: complete
  timeout_s: 0.1

scheduling:
  policy: edf
  margin_s: 0.15
  window_entry_margin_mm: 0.0
  window_exit_margin_mm: 20.0

sorting:
  # Objects without a vision result, and objects with a defect to treat left untreated,
  # go off the line at the diverter: what leaves the line is treated or diverted.
  divert: [uninspected, missed]
