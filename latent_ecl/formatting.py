"""Numbers as reports and summaries print them."""


def format_number(x: float, digits: int = 3) -> str:
    """`digits` significant digits; values of 100 and more as grouped integers (6,000, not 6e+03)."""
    return f"{x:,.0f}" if abs(x) >= 100 else f"{x:.{digits}g}"
