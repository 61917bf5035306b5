image: lab.png
mode: trinary
resolution: 0.050000
origin: [-0.500000, -0.500000, 0.000000]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
# a glass wall along the corridor's upper side (west part): lidar returns drop out there with --realistic
dark_regions: [[1.5, 8.0, 7.0, 9.5]]
