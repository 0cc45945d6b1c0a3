"""Evaluators reproducing the LeRF-OVS, Ref-LeRF and ScanNet protocols."""

from gaussdet.eval.common import query_filename
from gaussdet.eval.groups import group_quality
from gaussdet.eval.lerf_ovs import evaluate_lerf_ovs, load_lerf_labels
from gaussdet.eval.ref_lerf import evaluate_ref_lerf
from gaussdet.eval.scannet import evaluate_scannet

__all__ = ["evaluate_lerf_ovs", "evaluate_ref_lerf", "evaluate_scannet", "group_quality", "load_lerf_labels",
           "query_filename"]
