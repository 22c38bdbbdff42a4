# @package group
# A generated pair for measuring a catalogue (`make bench-scale`): a smaller box of another brand,
# two flavours. Not one of the example groups: `make results` and the docs list those only.
name: honey_boxes
source: procedural
generator: foodbox
variants: [honey, chocolate]
params:
  size_m: [0.14, 0.05, 0.20]
  brand: CRISPY BITES
