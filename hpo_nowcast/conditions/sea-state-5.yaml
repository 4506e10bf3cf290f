# NATO STANAG 4194's open-ocean sea state 5: Hs 3.25 m (2.5 to 4), most probable modal period
# 9.7 s; the paper's heading and speed.
description: sea state 5, long-crested, stern-quartering from port at Fr 0.33
hs_m: 3.25
tp_s: 9.7
gamma: 3.3
heading_deg: 300
froude: 0.33
spreading: none
n_components: 200
