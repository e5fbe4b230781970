# Paper Table IV: the default without map-only keyframes (trajectories identical, sparser map).
base: L5.yaml
keyframes: {map_only: false}
