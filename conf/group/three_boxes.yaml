# Three flavours of one box: ambiguity is the max over the two other objects (paper, Eq. 3).
name: three_boxes
source: procedural
generator: foodbox
variants: [strawberry, blueberry, chocolate]
params:
  size_m: [0.16, 0.06, 0.22]
  brand: OAT CRUNCH
