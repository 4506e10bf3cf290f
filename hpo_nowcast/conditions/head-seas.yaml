# The paper's sea from ahead. Long-crested and symmetric: sway, roll, yaw and the rudder do
# not move (see short-crested for a sea that feeds them from every heading).
description: sea state 7, long-crested, head seas at Fr 0.33
hs_m: 7.0
tp_s: 9.2
gamma: 3.3
heading_deg: 180
froude: 0.33
spreading: none
n_components: 200
