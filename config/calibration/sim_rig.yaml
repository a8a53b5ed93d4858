%YAML 1.2
---
camera_count: 4
module_count: 2
cam0:
   name: m0_left
   module: 0
   role: left
   image_width: 752
   image_height: 582
   camera_matrix: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 988.37209302325584, 0., 377.60000000000002, 0.,
          988.37209302325584, 289.10000000000002, 0., 0., 1. ]
   dist_coeffs: !!opencv-matrix
      rows: 1
      cols: 5
      dt: d
      data: [ -0.059999999999999998, 0.029999999999999999, 0., 0., 0. ]
   rotation: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 0.99865073569226692, -0.033379856603981475,
          0.039780564028074498, 0., -0.76604444311897812,
          -0.64278760968653925, 0.051929838255997882,
          0.64192031930733606, -0.76501084669374031 ]
   translation: !!opencv-matrix
      rows: 3
      cols: 1
      dt: d
      data: [ -50.927050885315204, 16.069690242163482,
          517.20432289533289 ]
cam1:
   name: m0_right
   module: 0
   role: right
   image_width: 752
   image_height: 582
   camera_matrix: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 988.37209302325584, 0., 373.80000000000001, 0.,
          988.37209302325584, 291.39999999999998, 0., 0., 1. ]
   dist_coeffs: !!opencv-matrix
      rows: 1
      cols: 5
      dt: d
      data: [ -0.055, 0.025000000000000001, 0., 0., 0. ]
   rotation: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 0.99865073569226692, 0.033379856603981475,
          -0.039780564028074498, 0., -0.76604444311897812,
          -0.64278760968653925, -0.051929838255997882,
          0.64192031930733606, -0.76501084669374031 ]
   translation: !!opencv-matrix
      rows: 3
      cols: 1
      dt: d
      data: [ -48.938022683911491, 16.069690242163482,
          522.39730672093276 ]
cam2:
   name: m1_left
   module: 1
   role: left
   image_width: 752
   image_height: 582
   camera_matrix: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 988.37209302325584, 0., 376.69999999999999, 0.,
          988.37209302325584, 292.30000000000001, 0., 0., 1. ]
   dist_coeffs: !!opencv-matrix
      rows: 1
      cols: 5
      dt: d
      data: [ -0.065000000000000002, 0.035000000000000003, 0., 0., 0. ]
   rotation: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 0.99865073569226692, 0.033379856603981475,
          0.039780564028074498, 0., -0.76604444311897812,
          0.64278760968653925, 0.051929838255997882,
          -0.64192031930733606, -0.76501084669374031 ]
   translation: !!opencv-matrix
      rows: 3
      cols: 1
      dt: d
      data: [ -50.927050885315204, -16.069690242163482,
          517.20432289533289 ]
cam3:
   name: m1_right
   module: 1
   role: right
   image_width: 752
   image_height: 582
   camera_matrix: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 988.37209302325584, 0., 374.69999999999999, 0.,
          988.37209302325584, 288.30000000000001, 0., 0., 1. ]
   dist_coeffs: !!opencv-matrix
      rows: 1
      cols: 5
      dt: d
      data: [ -0.058000000000000003, 0.028000000000000001, 0., 0., 0. ]
   rotation: !!opencv-matrix
      rows: 3
      cols: 3
      dt: d
      data: [ 0.99865073569226692, -0.033379856603981475,
          -0.039780564028074498, 0., -0.76604444311897812,
          0.64278760968653925, -0.051929838255997882,
          -0.64192031930733606, -0.76501084669374031 ]
   translation: !!opencv-matrix
      rows: 3
      cols: 1
      dt: d
      data: [ -48.938022683911491, -16.069690242163482,
          522.39730672093276 ]
module0:
   left: 0
   right: 1
   rms_px: 0.
   baseline_mm: 52.000000000000007
module1:
   left: 2
   right: 3
   rms_px: 0.
   baseline_mm: 52.000000000000007
