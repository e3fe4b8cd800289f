"""The CPU's bf16 check: flags read from a cpuinfo file, one line for bf16 without hardware."""

from __future__ import annotations

from bevbert_jax import cpu

AMD = "processor\t: 0\nmodel name\t: AMD EPYC 7B13\nflags\t\t: fpu sse2 avx avx2 fma\n\n"
SAPPHIRE = "model name\t: Intel Xeon 8481C\nflags\t\t: avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n"


def _file(tmp_path, text):
    p = tmp_path / "cpuinfo"
    p.write_text(text)
    return str(p)


def test_flags_and_description(tmp_path):
    amd, intel = _file(tmp_path, AMD), str(tmp_path / "intel")
    open(intel, "w").write(SAPPHIRE)
    assert cpu.bf16_flags(cpu.cpu_flags(amd)) == []
    assert cpu.bf16_flags(cpu.cpu_flags(intel)) == ["amx_bf16", "avx512_bf16"]
    assert cpu.describe(amd) == "AMD EPYC 7B13; avx2; bf16: none"
    assert (
        cpu.describe(intel)
        == "Intel Xeon 8481C; avx2, avx512f, amx_tile; bf16: amx_bf16, avx512_bf16"
    )
    assert cpu.cpu_flags(str(tmp_path / "absent")) is None


def test_one_line_only_for_bf16_on_a_cpu_without_it(tmp_path, capsys):
    amd = _file(tmp_path, AMD)
    line = cpu.warn_slow_bf16("cpu", amd)
    assert "AMD EPYC 7B13" in line and "amx_bf16" in line
    assert capsys.readouterr().err.strip() == line
    assert cpu.warn_slow_bf16("cpu", amd) == line and capsys.readouterr().err == ""  # once
    intel = str(tmp_path / "intel")
    open(intel, "w").write(SAPPHIRE)
    assert cpu.warn_slow_bf16("cpu", intel) is None
    assert cpu.warn_slow_bf16("gpu", amd) is None
    assert cpu.warn_slow_bf16("cpu", str(tmp_path / "absent")) is None  # cannot tell: silent
