# Two bottles revolved from one profile; the wrap-around labels differ only on the front region.
name: bottles
source: procedural
generator: bottle
variants: [lemon, strawberry]
params:
  height_m: 0.22
  radius_m: 0.035
  brand: FRESH SODA
