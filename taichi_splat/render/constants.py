"""Constants shared by the rasterisers' buffers."""

MAX_LIGHTS = 8
DEPTH_FAR_BITS = 0x7F7FFFFF  # bit pattern of the largest finite f32
NO_ID = 0x7FFFFFFF
FIXED = 65536.0  # fixed-point scale of the blending sums (2^16)
NO_KEY = (DEPTH_FAR_BITS << 32) | NO_ID  # packed (depth bits, id) of an empty pixel
TILE = 16  # high-res pixels per side of a screen tile (splat rasteriser)
