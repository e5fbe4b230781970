# Paper Table IV: the default in hybrid mode (alternate frames by ICP, Sec. III-G).
base: L5.yaml
hybrid: {enabled: true}
