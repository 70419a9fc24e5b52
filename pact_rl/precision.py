"""bf16 only where it pays: the one rule that decides whether the policy (the demo, evaluate,
harvest, diagnose-policy, forecast_quality) and the training recipes run under bf16 autocast (the
learned reviewer has no bf16 switch: it runs fp32).

``bf16`` settings everywhere take ``"auto"`` (the default where the policy runs), ``"true"`` or
``"false"`` (also Python ``True`` / ``False`` / ``None`` = auto, and ``1/0``, ``yes/no``,
``on/off`` in any case). ``true`` and ``false`` force the choice; ``auto`` turns bf16 on only
where the device computes it natively (:func:`native_bf16`):

* **CPU**: the CPU has AMX (every AMX CPU so far has AMX-BF16) or AVX512_BF16
  (``torch.cpu._is_amx_tile_supported()`` /
  ``torch.cpu._is_avx512_bf16_supported()``, else the ``amx_bf16`` / ``avx512_bf16`` flags of
  ``/proc/cpuinfo``), oneDNN is not capped below it (``ONEDNN_MAX_CPU_ISA``, or the legacy
  ``DNNL_MAX_CPU_ISA``, unset or naming a bf16-capable ISA), and ATen's vector kernels are not
  capped to AVX2 or scalar code (``torch.backends.cpu.get_cpu_capability()``, which
  ``ATEN_CPU_CAPABILITY`` lowers). On a CPU without them bf16 autocast is emulated: measured on an
  AVX2-only AMD EPYC, a policy proposal took 1.85 s in bf16 against 0.37 s in fp32, and training
  ran at 0.5 against 8.2 windows/s; on the Intel CPUs with AMX where the README's figures were
  measured, bf16 matmul ran ~10x fp32.
* **CUDA**: ``torch.cuda.is_bf16_supported()``.
* anything else: fp32.

:func:`resolve_bf16` returns a :class:`Bf16Choice` (the choice, what was asked for and a sentence
saying why); every run prints it in its header and saves :meth:`Bf16Choice.as_dict` in its record
(``eval_info.json``'s ``"precision"``, ``run.json``'s ``"precision"``).

Examples:
    >>> choice = resolve_bf16("auto")
    >>> choice.enabled in (True, False), choice.requested
    (True, 'auto')
    >>> resolve_bf16("false").enabled
    False
"""

from __future__ import annotations

import os
from dataclasses import dataclass

# torch is imported inside the functions that ask it, so parsing a setting (add_bf16_argument, the
# command line's parsers) needs no torch import.

__all__ = ["BF16_CHOICES", "Bf16Choice", "bf16_request", "bf16_setting", "native_bf16", "resolve_bf16",
           "add_bf16_argument", "cpu_model", "cpu_summary"]

BF16_CHOICES = ("auto", "true", "false")
_TRUE = ("true", "1", "yes", "on")
_FALSE = ("false", "0", "no", "off")
ONEDNN_ENV = ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA")
# oneDNN ISA names (upper case) at or above which it has native bf16 kernels; "ALL" = no cap
ONEDNN_BF16_ISAS = ("AVX512_CORE_BF16", "AVX512_CORE_FP16", "AVX512_CORE_AMX", "AVX512_CORE_AMX_FP16",
                    "AVX10_1_512", "AVX10_1_512_AMX", "AVX10_1_512_AMX_FP16", "AVX10_2_512",
                    "AVX10_2_512_AMX_2", "ALL")
_SLOW = "bf16 autocast is emulated and slower here"


@dataclass(frozen=True)
class Bf16Choice:
    """What a run's ``bf16`` setting resolved to.

    Args:
        enabled: run under bf16 autocast.
        requested: the setting, normalized: ``"auto"``, ``"true"`` or ``"false"``.
        reason: one sentence: the choice and why (for ``auto``, the device's capability; for a
            forced value, what ``auto`` would have picked).
        device: the device type the choice is for (``"cpu"``, ``"cuda"``, ...).
    """

    enabled: bool
    requested: str
    reason: str
    device: str = "cpu"

    @property
    def dtype(self) -> str:
        return "bf16" if self.enabled else "fp32"

    def as_dict(self) -> dict:
        """The record's form: ``{"bf16", "requested", "reason", "device"}``."""
        return {"bf16": self.enabled, "requested": self.requested, "reason": self.reason, "device": self.device}

    def __str__(self) -> str:
        return self.reason


def bf16_request(value, *, field: str = "bf16") -> str:
    """``value`` as ``"auto"``, ``"true"`` or ``"false"``.

    Args:
        value: ``None`` (auto), a bool, ``0``/``1``, a :class:`Bf16Choice` (its ``requested``) or a
            string ``auto``/``true``/``false``/``1``/``0``/``yes``/``no``/``on``/``off`` in any case.
        field: the setting's name in the error message (e.g. ``"train.bf16"``).

    Raises:
        ValueError: naming ``field``, the accepted values and what came.
    """
    if isinstance(value, Bf16Choice):
        return value.requested
    if value is None:
        return "auto"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int) and value in (0, 1):
        return "true" if value else "false"
    if isinstance(value, str):
        v = value.strip().lower()
        if v == "auto":
            return "auto"
        if v in _TRUE:
            return "true"
        if v in _FALSE:
            return "false"
    raise ValueError(f"{field}: expected auto, true or false (also True/False/None, 1/0, yes/no, on/off), "
                     f"got {value!r}")


def bf16_setting(value, *, field: str = "bf16"):
    """``value`` as a config keeps it: ``True``, ``False`` or ``"auto"`` (see :func:`bf16_request`)."""
    return {"auto": "auto", "true": True, "false": False}[bf16_request(value, field=field)]


# ------------------------------------------------------------------------------------------ detection
def _cpuinfo_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _cpu_bf16_features() -> dict[str, bool]:
    """``{"amx": bool, "avx512_bf16": bool}``: what the CPU itself has (torch's checks, else
    ``/proc/cpuinfo``)."""
    import torch

    cpu = getattr(torch, "cpu", None)
    amx_check = getattr(cpu, "_is_amx_tile_supported", None)
    avx_check = getattr(cpu, "_is_avx512_bf16_supported", None)
    flags = None
    out = {}
    for key, check, flag in (("amx", amx_check, "amx_bf16"), ("avx512_bf16", avx_check, "avx512_bf16")):
        try:
            out[key] = bool(check()) if callable(check) else None
        except Exception:  # noqa: BLE001 - a private check that fails counts as unknown
            out[key] = None
        if out[key] is None:
            flags = _cpuinfo_flags() if flags is None else flags
            out[key] = flag in flags
    return out


def _cpu_capability() -> str:
    """ATen's CPU capability (``"AVX2"``, ``"AVX512"``, ``"DEFAULT"``, ...)."""
    import torch

    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # noqa: BLE001
        return "unknown"


def _onednn_cap() -> tuple[str, str] | None:
    """``(variable, value)`` of the oneDNN ISA cap in the environment, or None."""
    for name in ONEDNN_ENV:
        value = os.environ.get(name)
        if value and value.strip():
            return name, value.strip()
    return None


def native_bf16(device="cpu") -> tuple[bool, str]:
    """Whether ``device`` computes bf16 natively, and a clause saying why (module docstring).

    Args:
        device: a device or its name (``"cpu"``, ``"cuda"``, ``"cuda:0"``, ...).

    Returns:
        ``(native, detail)``, e.g. ``(False, "CPU capability AVX2, no AMX or AVX512_BF16 (bf16
        autocast is emulated and slower here)")``.
    """
    import torch

    kind = torch.device(device).type
    if kind == "cuda":
        if not torch.cuda.is_available():
            return False, "CUDA is not available"
        ok = bool(torch.cuda.is_bf16_supported())
        name = torch.cuda.get_device_name(torch.device(device))
        return ok, f"CUDA device {name} {'supports' if ok else 'does not support'} bf16"
    if kind != "cpu":
        return False, f"device {kind}: auto picks bf16 only on CPUs with AMX/AVX512_BF16 and CUDA"
    cap = _cpu_capability()
    feats = _cpu_bf16_features()
    has = [n for n, k in (("AMX", "amx"), ("AVX512_BF16", "avx512_bf16")) if feats.get(k)]
    if not has:
        return False, f"CPU capability {cap}, no AMX or AVX512_BF16 ({_SLOW})"
    what = " and ".join(has)
    onednn = _onednn_cap()
    if onednn is not None and onednn[1].upper() not in ONEDNN_BF16_ISAS:
        return False, (f"CPU capability {cap}; the CPU has {what} but {onednn[0]}={onednn[1]} caps oneDNN "
                       f"below bf16 ({_SLOW})")
    if cap.upper() in ("DEFAULT", "AVX2", "AVX", "SSE", "UNKNOWN"):
        forced = os.environ.get("ATEN_CPU_CAPABILITY")
        why = f"ATEN_CPU_CAPABILITY={forced} caps" if forced else "torch caps"
        return False, f"CPU capability {cap}; the CPU has {what} but {why} ATen's kernels at {cap} ({_SLOW})"
    return True, f"CPU capability {cap}, the CPU has {what}"


def resolve_bf16(value="auto", device="cpu", *, field: str = "bf16") -> Bf16Choice:
    """The :class:`Bf16Choice` of a ``bf16`` setting on ``device``.

    Args:
        value: ``"auto"``/``None``, ``"true"``/``True``, ``"false"``/``False`` (and the other
            spellings :func:`bf16_request` takes); a :class:`Bf16Choice` is returned as it is.
        device: where the networks run.
        field: the setting's name in error messages.

    Raises:
        ValueError: ``value`` is none of the accepted values (naming ``field``).
    """
    if isinstance(value, Bf16Choice):
        return value
    import torch

    requested = bf16_request(value, field=field)
    kind = torch.device(device).type
    native, detail = native_bf16(device)
    if requested == "auto":
        return Bf16Choice(native, "auto", f"auto: {'bf16' if native else 'fp32'} — {detail}", kind)
    enabled = requested == "true"
    return Bf16Choice(enabled, requested, f"{field}={requested} forces {'bf16' if enabled else 'fp32'}; auto "
                                          f"would pick {'bf16' if native else 'fp32'} — {detail}", kind)


def add_bf16_argument(parser, *, default="auto", negative: bool = False, help: str | None = None) -> None:
    """Add ``--bf16 [auto|true|false]`` to an ``argparse`` parser (``--bf16`` alone means true; the
    value lands as ``True``, ``False`` or ``"auto"``, :func:`bf16_setting`).

    Args:
        parser: an ``argparse.ArgumentParser`` or argument group.
        default: the value without the flag (``None``: leave it to a config file).
        negative: also add ``--no-bf16`` (= ``--bf16 false``).
        help: the flag's help (default: the rule in one line).
    """
    import argparse

    def parse(raw: str):
        try:
            return bf16_setting(raw, field="--bf16")
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected auto, true or false, got {raw!r}") from None

    parser.add_argument("--bf16", nargs="?", const="true", default=default, type=parse, metavar="{auto,true,false}",
                        help=help or "bf16 autocast: auto (bf16 only where the CPU/GPU computes it natively: "
                                     "AMX or AVX512_BF16, CUDA bf16), true, false; --bf16 alone = true")
    if negative:
        parser.add_argument("--no-bf16", dest="bf16", action="store_const", const=False, help="--bf16 false")


# ---------------------------------------------------------------------------------------- the machine
def cpu_model() -> str | None:
    """The CPU's model name (``/proc/cpuinfo``'s ``model name``, else ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or None


def cpu_summary() -> str:
    """One line for a run's header:
    ``CPU: <model>, torch capability <cap>, <n> threads, bf16 auto -> <choice> — <why>``."""
    import torch

    native, detail = native_bf16("cpu")
    return (f"CPU: {cpu_model() or 'unknown'}, torch capability {_cpu_capability()}, "
            f"{torch.get_num_threads()} threads, bf16 auto -> {'bf16' if native else 'fp32'} — {detail}")
