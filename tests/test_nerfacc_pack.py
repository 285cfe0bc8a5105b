# nerfacc 0.5.3 tests/test_pack.py ported to nerfkern.nerfacc: only the imports of public names switched,
# device set to the CPU; nerfacc's private pure-torch helpers come from tests/nerfacc_oracles.py (vendored).
import pytest
import torch

device = "cpu"  # ported to nerfkern.nerfacc: CPU


@pytest.mark.skipif(not torch.cuda.is_available, reason="No CUDA device")
def test_pack_info():
    from nerfkern.nerfacc.pack import pack_info

    _packed_info = torch.tensor(
        [[0, 1], [1, 0], [1, 4]], dtype=torch.int32, device=device
    )
    ray_indices = torch.tensor(
        [0, 2, 2, 2, 2], dtype=torch.int64, device=device
    )
    packed_info = pack_info(ray_indices, n_rays=_packed_info.shape[0])
    assert (packed_info == _packed_info).all()


if __name__ == "__main__":
    test_pack_info()
