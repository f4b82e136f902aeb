"""The paper's published measurement code, as printed in its Figures 5-8.

Kept verbatim in its steps (only wrapped in a function over a list of images)
so that ``paper`` mode can be checked against it bit for bit. It is the
independent path of the exactness test: nothing here calls the project's code.
"""

from __future__ import annotations

import math

import cv2
from scipy.spatial import distance as dist


def seed_measure(images):
    """Return (displacements, angles) as the seed code computes them."""
    measure_disp = []
    measure_angle = []
    # REFERENCE IMAGE #
    image = images[0]
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    gray = cv2.GaussianBlur(gray, (5, 5), 0)
    dst, thresh = cv2.threshold(gray, 120, 255, cv2.THRESH_BINARY_INV)
    cnts, hier = cv2.findContours(thresh.copy(), cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    cnts = sorted(cnts, key=cv2.contourArea, reverse=True)
    ipmc = cnts[1]
    refcircle = cnts[0]
    extBot = tuple(ipmc[ipmc[:, :, 1].argmax()][0])
    extTop = tuple(ipmc[ipmc[:, :, 1].argmin()][0])
    a = dist.euclidean(extTop, extBot)
    extLeft = tuple(refcircle[refcircle[:, :, 0].argmin()][0])
    extRight = tuple(refcircle[refcircle[:, :, 0].argmax()][0])
    pixelsPerMetric = dist.euclidean(extLeft, extRight) / 50
    for image in images:
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        gray = cv2.GaussianBlur(gray, (5, 5), 0)
        _dst, thresh = cv2.threshold(gray, 120, 255, cv2.THRESH_BINARY_INV)
        cnts, _hier = cv2.findContours(thresh.copy(), cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
        cnts = sorted(cnts, key=cv2.contourArea, reverse=True)
        ipmc = cnts[1]
        extBot2 = tuple(ipmc[ipmc[:, :, 1].argmax()][0])
        b = dist.euclidean(extTop, extBot2)
        c = dist.euclidean(extBot2, extBot)
        d2 = c / pixelsPerMetric
        measure_disp.append(d2)
        # law of cosines to calculate angle
        x = (a * a) + (b * b) - (c * c)
        y = 2 * a * b
        angle_gamma = math.acos(x / y)
        angle_gamma = math.degrees(angle_gamma)
        measure_angle.append(angle_gamma)
    return measure_disp, measure_angle
