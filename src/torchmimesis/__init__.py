"""torchmimesis: HMM proto-symbol mimesis from one monocular camera, in PyTorch.

Public names are imported lazily so that ``import torchmimesis`` stays cheap and a
module's own imports (pytorch-kinematics, matplotlib, ...) are paid only when used.
"""
from importlib import import_module

__version__ = "0.1.0"

# public name -> module that defines it
_EXPORTS = {
    # the body and the camera
    "Humanoid": "kinematics",
    "Camera": "camera",
    "cartesian_to_spherical": "camera",
    "pose_to_matrix": "rigid",
    "matrix_to_pose": "rigid",
    "transform_points": "rigid",
    "invert_transform": "rigid",
    "check_rigid": "rigid",
    "position_error_mm": "rigid",
    "yaw_error_deg": "rigid",
    # the simulator
    "observe": "occlusion",
    "visibility": "occlusion",
    # HMM math and modules
    "gmm_component_log_prob": "gaussian",
    "gmm_log_prob": "gaussian",
    "cholesky_safe": "gaussian",
    "condition_gaussian": "gaussian",
    "GaussianScorer": "gaussian_scorer",
    "GaussianMixtureHMM": "hmm",
    "ProtoSymbols": "symbols",
    "SymbolSpace": "space",
    # moving symbols between spaces
    "symbols_to_cartesian": "convert",
    "symbols_transform": "convert",
    "symbols_to_image": "projection",
    "symbols_to_spherical": "projection",
    "convert_for_view": "convert",
    "propagate_linearized": "propagate",
    "propagate_monte_carlo": "propagate",
    "propagate_unscented": "propagate",
    # the recognizer's stages
    "estimate_pose": "pose",
    "PoseInfo": "pose",
    "sequence_poses": "sequence_pose",
    "ViewModel": "view",
    "ViewCache": "view",
    "Decoder": "decode",
    "Mimesis": "mimesis",
    "MimesisConfig": "mimesis",
    "Imitation": "mimesis",
    # deployment: recognizers exported with torch.export / TorchScript (saved by torchmimesis.export)
    "JointRecognizer": "recognizers",
    "ViewRecognizer": "recognizers",
    "CameraRecognizer": "recognizers",
    "StreamingRecognizer": "recognizers",
    "StreamingViewRecognizer": "recognizers",
    "StreamingCameraRecognizer": "recognizers",
    "ViewDecoder": "recognizers",
    # data
    "load_beh": "data",
    "load_motion_dir": "data",
    "synthetic_motions": "synthetic",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'torchmimesis' has no attribute {name!r}")
    value = getattr(import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
