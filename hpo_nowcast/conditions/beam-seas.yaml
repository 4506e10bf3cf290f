description: sea state 7, long-crested, beam seas from port at Fr 0.33
hs_m: 7.0
tp_s: 9.2
gamma: 3.3
heading_deg: 270
froude: 0.33
spreading: none
n_components: 200
