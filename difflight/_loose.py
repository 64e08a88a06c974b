"""Loose parameters and bounds (diagnose, :mod:`difflight._diagnostics`): which fitted
values sit at a bound of their range, and which the image fixes only in name, whatever the
Jacobian's rank says. :func:`loose` reports undetermined, with a sentence each: a cone
angle with an sd beyond a quarter of its range; a falloff with an sd beyond its value; the
pair that an extreme falloff ties; a cone angle tied to an undetermined falloff; either
cone angle when the other and falloff are undetermined.
"""

from __future__ import annotations

import math

import numpy as np

from ._lights import SpotLight


def at_bounds(lights, free_per) -> list[str]:
    """Free parameters that ended on (or numerically at) the edge of their range: a
    stationary point there is often the data asking for a different model."""
    out = []
    for i, (lt, names) in enumerate(zip(lights, free_per)):
        if not isinstance(lt, SpotLight):
            continue
        th, ph = math.degrees(float(lt.theta)), math.degrees(float(lt.phi))
        if "phi" in names and ph > 179.5:
            out.append(f"light{i}.phi_deg = {ph:.2f} (180: the beam is wider than a cone)")
        if "theta" in names and th < 0.05:
            out.append(f"light{i}.theta_deg = {th:.3f} (0: no inner cone)")
        if ("theta" in names or "phi" in names) and ph - th < 0.05:
            out.append(f"light{i}: theta = phi (a hard-edged cone)")
        if "falloff" in names and not (0.01 < float(lt.falloff) < 50.0):
            out.append(f"light{i}.falloff = {float(lt.falloff):.3g} (extreme)")
    return out


_LOOSE_DEG = 45.0  # a cone angle whose sd exceeds a quarter of its range is undetermined
_TIED_DEG, _TIED_CORR = 1.0, 0.99  # a cone angle this loose and this tied to a loose falloff


def loose(lights, free_per, names: list[str], std, undetermined: set[int],
           correlation=None) -> list[str]:
    """Parameters the image fixes only in name: adds their indices to ``undetermined`` and
    returns a sentence each. With an extreme falloff the penumbra fixes one combination of
    the cone (as F grows, ``((rho - cp) / (ct - cp))^F -> exp(-F (ct - rho) / (ct - cp))``:
    only ``F / (ct - cp)``; as F -> 0 the spot is flat out to phi and theta drops out); a
    cone angle whose reported sd spans more than a quarter of its range is not determined
    whatever the rank says. A cone angle whose sd exceeds :data:`_TIED_DEG` and whose
    correlation with an undetermined falloff exceeds :data:`_TIED_CORR` is fixed only
    together with it (E3's falloff 30: phi 39.6 against 50, sd 14.9, correlation 1.000)."""
    out, paired = [], set()
    index = {n: j for j, n in enumerate(names)}
    for i, (lt, free) in enumerate(zip(lights, free_per)):
        if not isinstance(lt, SpotLight) or "falloff" not in free:
            continue
        f, pair = float(lt.falloff), None
        if f > 50.0 and "phi" in free:
            pair, why = "phi_deg", (f"with falloff {f:.3g} the penumbra fixes only falloff / "
                                    "(cos(theta/2) - cos(phi/2)), not phi and falloff apart")
        elif f < 0.01 and "theta" in free:
            pair, why = "theta_deg", f"with falloff {f:.2g} the spot is flat out to phi"
        if pair is not None:
            js = [index[f"light{i}.{k}"] for k in (pair, "falloff") if f"light{i}.{k}" in index]
            if js and not set(js) <= undetermined:
                paired.update(set(js) - undetermined)
                undetermined.update(js)
                out.append(f"light{i}.{pair}, light{i}.falloff: {why}")
    for j, n in enumerate(names):
        if j in undetermined:
            continue
        if n.endswith(("theta_deg", "phi_deg")) and float(std[j]) > _LOOSE_DEG:
            undetermined.add(j)
            out.append(f"{n}: its sd ({float(std[j]):.3g} deg) spans more than a quarter of "
                       "its range: the image barely constrains it")
        light = lights[int(n[5:].split(".")[0])] if n.startswith("light") else None
        if n.endswith(".falloff") and float(std[j]) > float(light.falloff):
            undetermined.add(j)
            out.append(f"{n}: its sd ({float(std[j]):.3g}) exceeds its value "
                       f"({float(light.falloff):.3g}): not even its scale is determined")
    for j, n in enumerate(names):
        k = index.get(n.split(".")[0] + ".falloff")
        if correlation is None or j in undetermined or k not in undetermined \
                or not n.endswith(("theta_deg", "phi_deg")) or float(std[j]) <= _TIED_DEG:
            continue
        rho = float(np.asarray(correlation)[j, k])
        if abs(rho) > _TIED_CORR:
            undetermined.add(j)
            paired.add(j)  # the pair is loose, not the penumbra: the other angle may stand
            out.append(f"{n}: its sd ({float(std[j]):.3g} deg) comes from the falloff "
                       f"(correlation {rho:+.3f}), which the image does not determine: it "
                       "fixes them only together")
    for i in range(len(lights)):  # a cone angle read against a penumbra the image does not fix
        js = {k: index.get(f"light{i}.{k}") for k in ("theta_deg", "phi_deg", "falloff")}
        if None in js.values():
            continue
        for angle, other in (("theta_deg", "phi_deg"), ("phi_deg", "theta_deg")):
            if js[angle] not in undetermined \
                    and {js[other], js["falloff"]} <= undetermined - paired:
                undetermined.add(js[angle])
                out.append(f"light{i}.{angle}: placed against a penumbra ({other[:-4]}, "
                           "falloff) that the image does not determine, so not determined "
                           "either")
    return out
