"""The HTML run report: the data it shows (`data`), the page (`page`), its charts and tables."""

from pipeline.report.data import ReportData, ReportLimits, explained_share_2d, pca_2d, render_colored_points_png
from pipeline.report.page import (
    ASSETS_DIR,
    RenderedReport,
    data_folder,
    render_report,
    render_report_html,
    report_files,
    write_report,
)

__all__ = [
    "ASSETS_DIR",
    "RenderedReport",
    "ReportData",
    "ReportLimits",
    "data_folder",
    "explained_share_2d",
    "pca_2d",
    "render_colored_points_png",
    "render_report",
    "render_report_html",
    "report_files",
    "write_report",
]
