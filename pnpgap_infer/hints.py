"""Install hints: the one place that says which command installs a missing optional piece.

pnpgap is installed from a checkout (it is not on PyPI), so an extra is named as
``pip install -e '.[extra]'`` run in the repository; torch comes first from PyTorch's CPU wheel
index, pinned to the ``+cpu`` build (PyPI's Linux wheel is the CUDA one).
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["TORCH_CPU_INSTALL", "checkout_install", "needs"]

#: The CPU build of torch, as PyTorch documents it (PyPI's Linux wheel pulls CUDA).
TORCH_CPU_INSTALL = (
    "pip install --extra-index-url https://download.pytorch.org/whl/cpu 'torch==2.13.0+cpu'"
)


def checkout_install(*extras: str) -> str:
    """``pip install -e '.[a,b]'`` (run in the pnpgap repository)."""
    if not extras:
        raise ValueError("checkout_install needs at least one extra")
    return f"pip install -e '.[{','.join(extras)}]' (in the pnpgap repository)"


def needs(
    what: str,
    missing: str,
    *,
    extras: Sequence[str] = (),
    packages: Sequence[str] = (),
    torch: bool = False,
) -> str:
    """One-line hint: ``"<what> needs <missing>: <command>"``.

    Args:
        what: the feature that failed, e.g. ``"reading .pcd scans"`` (may be empty when the
            caller puts its own subject first).
        missing: the absent module(s), e.g. ``"pypcd4"``.
        extras: pnpgap extras that bring it (installed from the checkout).
        packages: plain PyPI packages that bring it, when no extra does (e.g. ``faiss-cpu``).
        torch: torch must be installed first (CPU build).
    """
    if not extras and not packages:
        raise ValueError("needs() must name an extra or a package")
    steps = [TORCH_CPU_INSTALL] if torch else []
    if packages:
        steps.append(f"pip install {' '.join(packages)}")
    if extras:
        steps.append(checkout_install(*extras))
    lead = f"{what} needs" if what else "needs"
    return f"{lead} {missing}: {' && '.join(steps)}"
