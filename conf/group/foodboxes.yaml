# Two cereal boxes of one brand: same size and artwork; only the front panel (-Y) shows a
# different flavour picture and word.
name: foodboxes
source: procedural
generator: foodbox
variants: [strawberry, blueberry]
params:
  size_m: [0.19, 0.07, 0.26]
  brand: OAT CRUNCH
