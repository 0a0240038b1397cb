"""Scene flow (spec scene-flow.md): data, the sample contract and the metrics here; the network is
`dvlo.flow.network.SceneFlowNet` (config `dvlo.flow.config.FlowNetConfig`, trainer `dvlo.flow.train`), imported on
demand so that the data side does not load it."""

from dvlo.flow.evaluate import ZeroFlowPredictor, evaluate_flow, open_flow_dataset, write_metrics_json
from dvlo.flow.io import read_flo, read_flow, read_occlusion_png, read_pfm, write_flo, write_occlusion_png, write_pfm
from dvlo.flow.metrics import COUNT_KEYS, METRIC_KEYS, FlowMetrics, format_metrics, sample_metrics
from dvlo.flow.sample import FlowPrediction, FlowPredictor, FlowSample, PointSampler, SamplingConfig, collate_flow
from dvlo.flow.sim import SimFlowConfig, SimFlowDataset
from dvlo.flow.things import FlyingThings3DSubset, ThingsConfig

__all__ = [
    "COUNT_KEYS",
    "METRIC_KEYS",
    "FlowMetrics",
    "FlowPrediction",
    "FlowPredictor",
    "FlowSample",
    "FlyingThings3DSubset",
    "PointSampler",
    "SamplingConfig",
    "SimFlowConfig",
    "SimFlowDataset",
    "ThingsConfig",
    "ZeroFlowPredictor",
    "collate_flow",
    "evaluate_flow",
    "format_metrics",
    "open_flow_dataset",
    "read_flo",
    "read_flow",
    "read_occlusion_png",
    "read_pfm",
    "sample_metrics",
    "write_flo",
    "write_metrics_json",
    "write_occlusion_png",
    "write_pfm",
]
