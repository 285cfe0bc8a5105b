"""Reference twin of :class:`nerfkern.PropNetEstimator`: the same estimator on the reference
ops (:func:`nerfkern.reference.importance_sampling`, the reference transmittance and
:func:`nerfkern.reference.pdf_loss`; no Warp)."""

from nerfkern.estimators.prop_net import PropNetEstimator as _PropNetEstimator

__all__ = ["PropNetEstimator"]


class PropNetEstimator(_PropNetEstimator):
    """Twin of :class:`nerfkern.PropNetEstimator` on the pure-torch reference ops."""

    def _ops(self):
        from nerfkern.reference import pdf, rendering

        return pdf.importance_sampling, rendering.render_transmittance_from_density, pdf.pdf_loss
