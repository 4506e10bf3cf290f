# The seed paper's condition: the default, whose runs the package has always generated.
description: sea state 7, long-crested JONSWAP, stern-quartering from port at Fr 0.33
hs_m: 7.0
tp_s: 9.2
gamma: 3.3
heading_deg: 300
froude: 0.33
spreading: none
n_components: 200
