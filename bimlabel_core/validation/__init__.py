"""Automatic labels against manual ones: p_o, IoU, boundary F, and the validation report."""
