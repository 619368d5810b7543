"""The one entry of the correspondence fit: the inputs checked once, then the direct fit
(``fitting.py``, thesis ch. 3) or, above a size, the coarse-to-fine fit through a proxy
(``multiresolution.py``, issue 14), which itself runs the direct fit on the proxies.
"""
import time

from . import multiresolution
from .fitting import FitInputs, fit_direct
from .orientation import orientation_record

__all__ = ["fit_correspondence"]


def fit_correspondence(Vs, Fs, Vt, Ft, markers, settings=None, progress=None, coarse=None):
    """Fit one reference mesh onto the other and pair their triangles.

    Vs: (ns, 3), Fs: (ms, 3) source reference mesh; Vt: (nt, 3), Ft: (mt, 3) target
    reference mesh (any units, placements, resolutions; several components, holes,
    degenerate triangles allowed). markers: (K, 2) (source_vertex, target_vertex).
    settings: FitSettings or None (defaults). progress: optional callable
    ``progress(fraction in [0, 1], message)``; exceptions it raises propagate.
    coarse: None = coarse-to-fine above ``multiresolution.COARSE_ABOVE`` fitted triangles
    (through a proxy, see multiresolution.py), False = always the direct fit, an int = the
    proxy's triangle count (coarse-to-fine whenever the fitted mesh is larger). Unless False, a
    fitted mesh onto an other mesh of more than ``multiresolution.OTHER_PROXY_ABOVE`` triangles
    is fitted onto that mesh's proxy, then refined at full resolution (multiresolution.py).

    Returns a ``Correspondence`` (pairs, fitted vertices in the other mesh's frame and
    units, which mesh was fitted, coverage statistics, phase timings in seconds).
    Raises CorrespondenceError / MarkerError (the error family's kinds) on bad input.
    """
    t_start = time.perf_counter()
    if progress is not None:
        progress(0.0, "checking meshes")
    fit = FitInputs(Vs, Fs, Vt, Ft, markers, settings)
    proxy = multiresolution.proxy_size(fit.Ff.shape[0], coarse)
    other = multiresolution.other_proxy_size(fit.Fo.shape[0], coarse)
    if not proxy and not other:
        return fit_direct(fit, progress, t_start)
    corr = multiresolution.fit_coarse_to_fine(fit.Vs, fit.Fs, fit.Vt, fit.Ft, fit.M, fit.settings,
                                              fit.fitted, proxy, progress, t_start, other)
    corr.timings["validate"] = fit.timings["validate"]
    # the orientation is the full meshes' (the proxy fit's own is of the proxies)
    orientation_stats, corr.orientation = orientation_record(fit.similarity, fit.Vs, fit.M,
                                                             fit.settings.orient)
    corr.stats.update(orientation_stats)
    return corr
