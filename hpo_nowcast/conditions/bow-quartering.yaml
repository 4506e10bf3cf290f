# 30 deg from the beam towards the bow, as the paper's 300 deg is 30 deg towards the stern.
description: sea state 7, long-crested, bow-quartering from port at Fr 0.33
hs_m: 7.0
tp_s: 9.2
gamma: 3.3
heading_deg: 240
froude: 0.33
spreading: none
n_components: 200
