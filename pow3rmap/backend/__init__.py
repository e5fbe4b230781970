"""The backend: global Sim(3) optimisation over keyframes (paper Sec. III-E)."""
