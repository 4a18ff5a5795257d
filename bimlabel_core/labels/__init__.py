"""Labels of a batch of photos: element labels (RLE, boxes, polygons, hulls), label PNGs, COCO records."""
