"""Rerun blueprints: how a vforest recording is laid out when it opens.

The entity paths written by :mod:`vforest.viewer.query_trace` and
:mod:`vforest.viewer.build_trace` are defined here, next to the views that show
them, so the two cannot drift apart.
"""

from __future__ import annotations

# ---- query recordings -------------------------------------------------------
Q_IMAGE = "query/image"  # EncodedImage (JPEG, downscaled)
Q_KEYPOINTS = "query/image/keypoints"  # Points2D in the downscaled image's pixels
Q_SIMILARITY = "query/centroid_similarity"  # BarChart, one bar per cluster
Q_VISITED = "query/clusters_visited"  # BarChart, 1 = searched, 0 = not
Q_PREDICTION = "query/prediction"  # TextDocument (markdown)
Q_HITS = "query/hits"  # hits/<rank>/thumbnail (EncodedImage) or hits/<rank>/placeholder (TextDocument)
Q_HITS_TABLE = "query/hits_table"  # TextDocument (markdown table of the top-k)
Q_HIT_SCORES = "query/hit_scores"  # BarChart of the top-k scores, rank order
Q_LOG = "log"  # TextLog, one line per query
Q_TIMINGS = "timings_ms"  # Scalars, one series per stage (names: static SeriesLines)
Q_METRICS = "metrics"  # metrics/<name>: Scalars (confidence, top_score, budget_exhausted, ...)
Q_SUMMARY = "summary"  # TextDocument written at close()
Q_MATCHES = "query/matches"  # matches/<rank>: query | hit side by side (EncodedImage) + inliers (LineStrips2D)

QUERY_TIMELINE = "query"  # sequence: 0, 1, 2, ... per logged query
WALL_TIMELINE = "wall_time"  # timestamp of the query

# ---- build recordings -------------------------------------------------------
B_DESCRIPTORS = "build/descriptors_pca"  # Points2D, one per image, coloured by cluster
B_CENTROIDS = "build/descriptors_pca/centroids"  # Points2D, labelled "c<k>"
B_SIZES = "build/cluster_sizes"  # BarChart
B_WORDS = "build/words_per_tree"  # BarChart
B_STAGE_TIMINGS = "build/stage_timings_ms"  # BarChart, one bar per stage (order in the summary)
B_TIMINGS = "build/timings_ms"  # build/timings_ms/<stage>: Scalars
B_METRICS = "build/metrics"  # build/metrics/<name>: Scalars (balance, distortion, ...)
B_THUMBS = "build/thumbnails"  # build/thumbnails/cluster_<c>: one mosaic per cluster, stacked
B_SUMMARY = "build/summary"  # TextDocument (markdown)
B_LOG = "build/log"  # TextLog

BUILD_TIMELINE = "build_step"


def query_blueprint(top_k: int = 5):
    """Query image + keypoints | top-k thumbnails | prediction; cluster bars, timings and log below."""
    import rerun.blueprint as rrb

    top_k = max(1, min(int(top_k), 12))
    hit_views = [rrb.Spatial2DView(origin=f"{Q_HITS}/{r}", name=f"hit #{r + 1}") for r in range(top_k)]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(origin=Q_IMAGE, name="query image + SIFT keypoints"),
                rrb.Vertical(
                    rrb.Grid(*hit_views, name="top-k hits"),
                    rrb.TextDocumentView(origin=Q_HITS_TABLE, name="hits"),
                    row_shares=[2, 1],
                ),
                rrb.TextDocumentView(origin=Q_PREDICTION, name="prediction"),
                column_shares=[2, 3, 1.2],
                name="query",
            ),
            rrb.Horizontal(
                rrb.Tabs(
                    rrb.BarChartView(origin=Q_SIMILARITY, name="centroid similarity"),
                    rrb.BarChartView(origin=Q_VISITED, name="clusters visited"),
                    rrb.BarChartView(origin=Q_HIT_SCORES, name="hit scores"),
                    name="clusters",
                ),
                rrb.TimeSeriesView(origin=Q_TIMINGS, name="stage timings (ms)"),
                rrb.TimeSeriesView(origin=Q_METRICS, name="confidence / budget / score"),
                rrb.Tabs(
                    rrb.TextLogView(origin=Q_LOG, name="queries"),
                    rrb.TextDocumentView(origin=Q_SUMMARY, name="summary"),
                ),
                rrb.Tabs(*[rrb.Spatial2DView(origin=f"{Q_MATCHES}/{r}", name=f"inliers #{r + 1}") for r in range(top_k)],
                         name="verified inliers"),
                name="clusters and timings",
            ),
            row_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed"),
        collapse_panels=False,
    )


def build_blueprint():
    """Descriptor PCA | cluster sizes, words per tree, timings | thumbnails per cluster, summary."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin=B_DESCRIPTORS, name="global descriptors (PCA), colour = cluster"),
            rrb.Vertical(
                rrb.BarChartView(origin=B_SIZES, name="cluster sizes"),
                rrb.BarChartView(origin=B_WORDS, name="words per tree"),
                rrb.BarChartView(origin=B_STAGE_TIMINGS, name="stage timings (ms)"),
                name="clusters",
            ),
            rrb.Vertical(
                rrb.Spatial2DView(origin=B_THUMBS, name="thumbnails per cluster"),
                rrb.Tabs(
                    rrb.TextDocumentView(origin=B_SUMMARY, name="summary"),
                    rrb.TextLogView(origin=B_LOG, name="log"),
                    rrb.TimeSeriesView(origin=B_METRICS, name="metrics"),
                ),
                row_shares=[3, 2],
            ),
            column_shares=[3, 2, 3],
        ),
        rrb.TimePanel(state="collapsed"),
    )
