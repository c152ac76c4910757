"""Drives `prc-learner label serve`'s page in headless Chromium through Selenium (WebDriver), as a
person would: key presses only, waiting after each for the page to show the server's answer.

usage: label_browser.py PLAN.json
PLAN: {"url": the URL the server printed, "windows": [annotator per window], "name_form": true to
       enter the first window's annotator id in the page's form instead of the URL,
       "steps": [[window, key], ...] with key one of left, right, equal, skip, undo,
       "screenshot": a PNG path or null (taken after the first step)}
Prints JSON: per step {"window", "key", "before", "after", "answers"}: the pair shown before and
after the key (null when the session is done) and the session's answer count after it.
"""
import json
import sys

from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support.ui import WebDriverWait

KEYS = {"left": Keys.ARROW_LEFT, "right": Keys.ARROW_RIGHT, "equal": "e", "skip": "s", "undo": "u"}
WAIT_S = 120  # a clip is rendered on its first request; a debug build takes a second or two


def body(driver):
    return driver.find_element(By.TAG_NAME, "body")


def settled(driver, after_seq):
    """The page has shown a state newer than `after_seq`, no request is in flight, and its clips
    (when it shows a pair) have loaded."""
    def ready(d):
        b = body(d)
        if int(b.get_attribute("data-seq")) <= after_seq or b.get_attribute("data-busy") != "0":
            return False
        if b.get_attribute("data-query") == "":
            return True
        return d.execute_script(
            "return [...document.querySelectorAll('#pair img')]"
            ".every(i => i.complete && i.naturalWidth > 0)")
    WebDriverWait(driver, WAIT_S).until(ready)
    error = driver.find_element(By.ID, "error").text
    if error:
        raise SystemExit(f"the page shows an error: {error}")


def shown(driver):
    q = body(driver).get_attribute("data-query")
    return None if q == "" else int(q)


def main():
    plan = json.load(open(sys.argv[1]))
    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for a in ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              "--window-size=900,650"]:
        opts.add_argument(a)
    driver = webdriver.Chrome(service=Service(executable_path="/usr/bin/chromedriver"), options=opts)
    try:
        handles = []
        for i, who in enumerate(plan["windows"]):
            if i > 0:
                driver.switch_to.new_window("window")
            if i == 0 and plan.get("name_form"):
                driver.get(plan["url"])
                field = driver.find_element(By.ID, "who-name")
                WebDriverWait(driver, WAIT_S).until(lambda d: field.is_displayed())
                field.send_keys(who, Keys.ENTER)
                WebDriverWait(driver, WAIT_S).until(lambda d: "annotator=" in d.current_url)
            else:
                driver.get(plan["url"] + "&annotator=" + who)
            settled(driver, 0)
            handles.append(driver.current_window_handle)
        out = []
        for n, (window, key) in enumerate(plan["steps"]):
            driver.switch_to.window(handles[window])
            # The other window's view may be stale: a reload shows what the server holds now.
            before = shown(driver)
            seq = int(body(driver).get_attribute("data-seq"))
            body(driver).send_keys(KEYS[key])
            settled(driver, seq)
            answers = driver.execute_script("return state.answers")
            out.append({"window": window, "key": key, "before": before, "after": shown(driver),
                        "answers": answers})
            if n == 0 and plan.get("screenshot"):
                driver.save_screenshot(plan["screenshot"])
        print(json.dumps(out))
    finally:
        driver.quit()


main()
