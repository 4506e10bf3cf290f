# The paper's sea, short-crested: a wind sea's cos-2s spreading (s = 15, about 20 deg of
# spread); each component comes from its own direction, so more components cover the spread.
description: sea state 7, short-crested (cos-2s, s = 15), stern-quartering from port at Fr 0.33
hs_m: 7.0
tp_s: 9.2
gamma: 3.3
heading_deg: 300
froude: 0.33
spreading: 15
n_components: 600
