# @package group
# A generated pair for measuring a catalogue (`make bench-scale`): a taller box of another brand.
name: tall_boxes
source: procedural
generator: foodbox
variants: [lemon, classic]
params:
  size_m: [0.22, 0.08, 0.30]
  brand: MORNING GRAIN
