"""The 51 object names of the GRAB dataset (ContactDB objects), the keys of the catalog."""

OBJECT_NAMES: tuple[str, ...] = (
    "airplane", "alarmclock", "apple", "banana", "binoculars", "bowl", "camera", "cubelarge",
    "cubemedium", "cubesmall", "cup", "cylinderlarge", "cylindermedium", "cylindersmall", "doorknob",
    "duck", "elephant", "eyeglasses", "flashlight", "flute", "fryingpan", "gamecontroller", "hammer",
    "hand", "headphones", "knife", "lightbulb", "mouse", "mug", "phone", "piggybank", "pyramidlarge",
    "pyramidmedium", "pyramidsmall", "scissors", "spherelarge", "spheremedium", "spheresmall", "stamp",
    "stanfordbunny", "stapler", "teapot", "toothbrush", "toothpaste", "toruslarge", "torusmedium",
    "torussmall", "train", "watch", "waterbottle", "wineglass",
)
