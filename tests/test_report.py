from hmc_usd.eval.report import replace_section


def test_replace_section_keeps_the_others(tmp_path):
    p = tmp_path / "B.md"
    replace_section(p, "I/O", "| a |\n")
    replace_section(p, "Speed", "## Speed\n\nfast\n\n### sub\n\nx\n")
    replace_section(p, "I/O", "| b |")
    text = p.read_text()
    assert text.count("## I/O") == 1 and "| b |" in text and "| a |" not in text
    assert "### sub" in text and text.index("## I/O") < text.index("## Speed")
    replace_section(p, "Speed", "slow")
    assert "### sub" not in p.read_text() and "slow" in p.read_text()
