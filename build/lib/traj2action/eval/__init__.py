"""Evaluation over the fixed trial sets through the control loop; reports with 95% intervals; plots."""
