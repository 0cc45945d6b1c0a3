import numpy as np

from gaussdet.io.detections import ImageDetections
from gaussdet.labelmap import build_label_map, label_map_image


def det(boxes, labels, w=20, h=10):
    return ImageDetections(np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels), np.zeros(len(labels)), w, h)


def test_empty_view_is_all_background():
    assert (build_label_map(ImageDetections.empty(20, 10), 20, 10) == -1).all()


def test_nested_boxes_smaller_on_top_regardless_of_order():
    for order in ([0, 1], [1, 0]):
        boxes = np.array([[0, 0, 20, 10], [5, 2, 9, 6]])[order]
        labels = np.array([0, 1])[order]
        lm = build_label_map(det(boxes, labels), 20, 10)
        assert (lm[2:6, 5:9] == 1).all() and lm[0, 0] == 0 and lm[8, 15] == 0


def test_weight_is_height_plus_width_not_area():
    # a: 10x1 (w+h = 11, area 10), b: 4x4 (w+h = 8, area 16): b is painted after a.
    lm = build_label_map(det([[0, 2, 10, 3], [2, 0, 6, 4]], [0, 1]), 20, 10)
    assert lm[2, 3] == 1 and lm[2, 8] == 0


def test_equal_weights_keep_detection_order_and_border_clipping():
    lm = build_label_map(det([[0, 0, 4, 4], [2, 2, 6, 6]], [0, 1]), 20, 10)
    assert lm[3, 3] == 1  # same weight: stable order, the later box ends on top
    lm = build_label_map(det([[-5, -5, 3.9, 3.9], [18.5, 8.2, 25, 14]], [0, 1]), 20, 10)
    assert (lm[:3, :3] == 0).all() and lm[3, 3] == -1  # truncation, exclusive end
    assert (lm[8:, 18:] == 1).all()  # touching the border: clipped


def test_resolution_scaling():
    lm = build_label_map(det([[10, 4, 20, 10]], [3], w=20, h=10), 10, 5)
    assert (lm[2:, 5:] == 3).all() and (lm[:2] == -1).all()


def test_debug_image():
    img = label_map_image(build_label_map(det([[0, 0, 5, 5]], [0]), 20, 10), ["mug"], np.zeros((10, 20, 3), np.uint8))
    assert img.shape == (10, 20, 3) and img[2, 2].any()


def test_masks_paint_the_object_not_its_box():
    from gaussdet.io.rle import encode

    ring = np.zeros((10, 20), bool)  # an L-shaped object: its box holds background
    ring[0:10, 0:3] = True
    ring[7:10, 0:12] = True
    small = np.zeros((10, 20), bool)
    small[2:4, 5:7] = True
    d = det([[0, 0, 12, 10], [5, 2, 7, 4]], [0, 1])
    d.masks = [encode(ring), encode(small)]
    lm = build_label_map(d, 20, 10, masks=True)
    assert (lm[ring & ~small] == 0).all() and (lm[small] == 1).all() and (lm[~ring & ~small] == -1).all()
    assert (build_label_map(d, 20, 10)[0:10, 0:12] >= 0).all()  # boxes: the paper's, the default of the function
    half = build_label_map(d, 10, 5, masks=True)  # nearest at pixel centres
    assert half[4, 0] == 0 and half[1, 2] == 1 and half[0, 4] == -1
    d.masks = [None, encode(small)]  # a detection without a mask paints its box
    lm = build_label_map(d, 20, 10, masks=True)
    assert (lm[0:10, 0:12][~small[0:10, 0:12]] == 0).all()


def test_cross_label_nms_paints_the_higher_scoring_label_of_one_object():
    # a bottle (label 0, 0.9) also boxed as "candle" (label 1, 0.4), slightly smaller: painted
    # smallest on top, the candle would win; with the NMS the bottle's own box does
    boxes = [[2, 1, 12, 9], [3, 1, 12, 9], [14, 2, 18, 6]]
    d = ImageDetections(np.asarray(boxes, np.float32), np.array([0, 1, 1]), np.array([0.9, 0.4, 0.3]), 20, 10)
    assert build_label_map(d, 20, 10)[5, 6] == 1
    lm = build_label_map(d, 20, 10, nms_iou=0.5)
    assert lm[5, 6] == 0 and lm[4, 15] == 1  # the other candle overlaps nothing: kept
    assert build_label_map(d, 20, 10, nms_iou=0.95)[5, 6] == 1  # IoU 0.9: not above 0.95


def test_cross_label_nms_keeps_same_label_boxes_and_unscored_images():
    from gaussdet.boxes import cross_label_nms

    b = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [0, 0, 10, 10], [20, 20, 30, 30]], float)
    # 1 (label 1) suppresses 0 and 2 (label 0); a suppressed box suppresses nothing
    assert cross_label_nms(b, np.array([0, 1, 0, 1]), np.array([0.5, 0.9, 0.4, 0.1]), 0.5).tolist() == [1, 3]
    assert cross_label_nms(b, np.array([0, 0, 0, 1]), np.array([0.5, 0.9, 0.4, 0.1]), 0.5).tolist() == [0, 1, 2, 3]
    nan = np.array([0.5, np.nan, 0.4, 0.1])  # Qwen2.5-VL gives no scores: nothing to rank by
    assert cross_label_nms(b, np.array([0, 1, 0, 1]), nan, 0.5).tolist() == [0, 1, 2, 3]
