"""3D Gaussian splatting (Kerbl et al. 2023) as parts of the NeRF system, on nerfkern's
splatting ops (:func:`nerfkern.gsplat.rasterization`):

* :mod:`.model` - :class:`GaussianModel`: the Gaussians' parameters, their initialisation
  (from a points array, or random points in the scene box), rendering of a camera;
* :mod:`.strategy` - :class:`DefaultStrategy`: gsplat's default densification (clone, split,
  prune, opacity reset) with its state, and the parameter/optimiser surgery it uses;
* :mod:`.loss` - L1 + D-SSIM;
* :mod:`.ply` - the standard 3DGS ``.ply`` (export and read back);
* :mod:`.trainer` - :class:`SplatTrainer`, the :class:`~nerfkern.nerf.train.Trainer` whose
  step renders one training view.
"""

from .loss import splat_loss
from .model import GaussianModel, camera_matrices, view_camera
from .ply import export_ply, read_ply
from .strategy import DefaultStrategy
from .trainer import SplatTrainer, train_splat

__all__ = ["GaussianModel", "camera_matrices", "view_camera", "DefaultStrategy", "splat_loss", "export_ply", "read_ply",
           "SplatTrainer", "train_splat"]
