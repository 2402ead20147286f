"""pydicom's reading of DICOM files, as JSON on stdout, for the navi-ct tests.

`dicom_reference.py dirs` prints the folders of pydicom's own test files and
of the pydicom-data package. `dicom_reference.py read FILE...` prints, per
file, the geometry attributes and the HU values (pixel_array * slope +
intercept) as pydicom decodes them, so the Rust loader is checked against a
reader nobody here wrote (and pydicom checks the Rust writer).
"""
import json
import os
import sys

import pydicom


def dirs():
    import pydicom.data
    ours = os.path.dirname(pydicom.data.get_testdata_file("CT_small.dcm"))
    try:
        import data_store  # the PyPI package pydicom-data

        extra = os.path.join(os.path.dirname(data_store.__file__), "data")
    except ImportError:
        extra = ""
    print(json.dumps({"pydicom": ours, "pydicom_data": extra}))


def floats(ds, name):
    v = ds.get(name)
    if v is None:
        return None
    try:
        return [float(x) for x in v]
    except TypeError:
        return [float(v)]


def read(paths):
    out = []
    for p in paths:
        ds = pydicom.dcmread(p)
        slope = float(ds.get("RescaleSlope", 1))
        intercept = float(ds.get("RescaleIntercept", 0))
        hu = (ds.pixel_array.astype("float64") * slope + intercept).ravel()
        required = [
            "SOPClassUID", "SOPInstanceUID", "StudyInstanceUID", "SeriesInstanceUID",
            "FrameOfReferenceUID", "Modality", "ImageType", "PatientName", "PatientID",
            "PatientBirthDate", "PatientSex", "StudyDate", "StudyTime", "StudyID",
            "AccessionNumber", "ReferringPhysicianName", "SeriesNumber", "InstanceNumber",
            "PositionReferenceIndicator", "Manufacturer", "SamplesPerPixel",
            "PhotometricInterpretation", "Rows", "Columns", "BitsAllocated", "BitsStored",
            "HighBit", "PixelRepresentation", "RescaleIntercept", "RescaleSlope", "KVP",
            "AcquisitionNumber", "SliceThickness", "ImagePositionPatient",
            "ImageOrientationPatient", "PixelSpacing", "PatientPosition",
        ]
        out.append({
            "path": p,
            "transfer_syntax": str(ds.file_meta.TransferSyntaxUID),
            "sop_class": str(ds.SOPClassUID),
            "rows": int(ds.Rows),
            "cols": int(ds.Columns),
            "ipp": floats(ds, "ImagePositionPatient"),
            "iop": floats(ds, "ImageOrientationPatient"),
            "pixel_spacing": floats(ds, "PixelSpacing"),
            "missing": [n for n in required if n not in ds],
            "hu": [float(x) for x in hu],
        })
    print(json.dumps(out))


if __name__ == "__main__":
    if sys.argv[1] == "dirs":
        dirs()
    else:
        read(sys.argv[2:])
