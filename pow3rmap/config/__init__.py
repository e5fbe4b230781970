"""Typed, frozen run configuration (`load_config`, `Config` and its sections).

Layout: `schema` holds the field helper (``doc(..., ge=, gt=, le=, lt=, choices=)``) and the one check of
declared rules; `run`, `frontend` and `mapping` hold the section dataclasses; `loader` builds a `Config` from
defaults, YAML files, ``--set`` and CLI flags.
"""

from .frontend import (HYBRID_ICP, DepthNoiseConfig, FeaturePoseConfig, GeometryPoseConfig, HybridConfig, IcpConfig,
                       KeyframeConfig, MatchingConfig, SitesConfig, TrackingConfig)
from .loader import Config, describe, load_config
from .mapping import BackendConfig, MapConfig, RelocConfig, RetrievalConfig, TsdfConfig
from .run import DataConfig, ModelConfig, OracleConfig, ResumeConfig, RuntimeConfig, SourceConfig, ViewerConfig
from .schema import Rule, Section, coerce, coerce_fields, doc, rule_problems

__all__ = ["Config", "load_config", "describe", "HYBRID_ICP", "DepthNoiseConfig", "DataConfig", "ModelConfig",
           "IcpConfig", "FeaturePoseConfig", "GeometryPoseConfig", "HybridConfig", "SitesConfig", "MatchingConfig",
           "TrackingConfig", "KeyframeConfig", "MapConfig", "TsdfConfig", "OracleConfig", "BackendConfig",
           "RetrievalConfig", "RelocConfig", "SourceConfig", "ResumeConfig", "ViewerConfig", "RuntimeConfig",
           "Rule", "Section", "coerce", "coerce_fields", "doc", "rule_problems"]
